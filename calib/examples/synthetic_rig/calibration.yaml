# endostereo stereo calibration. Camera 1 = left. X2 = R @ X1 + T (T in `units`).
# K in px; D: opencv k1 k2 p1 p2 k3 | rational k1 k2 p1 p2 k3 k4 k5 k6 | fisheye k1..k4.
format: endostereo-calibration
version: 1
units: mm
image_size: {width: 640, height: 480}
distortion_model: opencv
camera1:
  name: left
  K:
  - [560.0, 0.0, 322.0]
  - [0.0, 558.0, 241.0]
  - [0.0, 0.0, 1.0]
  D: [-0.28, 0.09, 0.0008, -0.0005, -0.01]
camera2:
  name: right
  K:
  - [555.0, 0.0, 317.0]
  - [0.0, 554.0, 236.0]
  - [0.0, 0.0, 1.0]
  D: [-0.26, 0.08, -0.0006, 0.0004, -0.012]
R:
- [0.9999260010113278, -0.002023945005783392, -0.011995672057355957]
- [0.0019759456617798044, 0.999990000136666, -0.004011890503564093]
- [0.012003671948023221, 0.0039878908315623, 0.9999200010933273]
T: [-5.0, 0.05, 0.1]
metadata: {description: 'synthetic endoscope-like rig of tests/test_calibration_charuco.py: 5 mm baseline, barrel distortion'}
