%YAML:1.0
---
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 560.0, 0.0, 322.0, 0.0, 558.0, 241.0, 0.0, 0.0, 1.0 ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.28, 0.09, 0.0008, -0.0005, -0.01 ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 555.0, 0.0, 317.0, 0.0, 554.0, 236.0, 0.0, 0.0, 1.0 ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.26, 0.08, -0.0006, 0.0004, -0.012 ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.9999260010113278, -0.002023945005783392, -0.011995672057355957, 0.0019759456617798044, 0.999990000136666, -0.004011890503564093, 0.012003671948023221, 0.0039878908315623, 0.9999200010933273 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -5.0, 0.05, 0.1 ]
image_width: 640
image_height: 480
distortion_model: "opencv"
units: "mm"
