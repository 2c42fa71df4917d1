%YAML:1.0
---
P1: !!opencv-matrix
   rows: 3
   cols: 4
   dt: d
   data: [ 451., 0., 320., 0., 0., 451., 240., 0., 0., 0., 1., 0. ]
P2: !!opencv-matrix
   rows: 3
   cols: 4
   dt: d
   data: [ 451., 0., 320., -33.825, 0., 451., 240., 0., 0., 0., 1., 0. ]
