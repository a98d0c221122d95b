%YAML 1.2
---
image_width: 1280
image_height: 1024
projector_width: 912
projector_height: 1140
K1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 3900.25, 0., 639.5, 0., 3899.75, 511.25, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.050000000000000003, 0.02, 0.00020000000000000001, -0.0001,
       0.001 ]
K2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 2500., 0., 455.5, 0., 2500., 569.5, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 4
   dt: d
   data: [ 0.010999999999999999, -0.002, 0.00029999999999999997, -0.0001 ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.70710678118654757, 0., 0.70710678118654746,
       0.28833018145812095, 0.91308894031230825, -0.28833018145812095,
       -0.64565138152127188, 0.40776045305957015, 0.64565138152127199 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -77.781745930520216, 30.416319960393302, 37.878348032660085 ]
E: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
F: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
rms: 0.123
