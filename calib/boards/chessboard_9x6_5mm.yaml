# chessboard 9 x 6 inner corners (10 x 7 squares), square 5 mm, board 50 x 35 mm
format: endostereo-board
version: 1
kind: chessboard
cols: 9
rows: 6
square_size: 5.0
units: mm
