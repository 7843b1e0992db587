# chessboard 9 x 6 inner corners (10 x 7 squares), square 1 square, board 10 x 7 square
format: endostereo-board
version: 1
kind: chessboard
cols: 9
rows: 6
square_size: 1.0
units: square
