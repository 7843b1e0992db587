# ChArUco 11 x 8 squares, square 3 mm, marker 2.25 mm, DICT_5X5_100, board 33 x 24 mm
format: endostereo-board
version: 1
kind: charuco
cols: 11
rows: 8
square_size: 3.0
marker_size: 2.25
dictionary: DICT_5X5_100
legacy_pattern: false
units: mm
