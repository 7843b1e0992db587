# ChArUco 9 x 7 squares, square 6 mm, marker 4.5 mm, DICT_5X5_100, board 54 x 42 mm
format: endostereo-board
version: 1
kind: charuco
cols: 9
rows: 7
square_size: 6.0
marker_size: 4.5
dictionary: DICT_5X5_100
legacy_pattern: false
units: mm
