%YAML 1.2
---
projector:
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 2500., 0., 455.5, 0., 2500., 569.5, 0., 0., 1. ]
   distortion_coefficients: !!opencv-matrix
      rows: 1
      cols: 4
      dt: d
      data: [ 0.010999999999999999, -0.002, 0.00029999999999999997,
          -0.0001 ]
   R: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 1., 0., 0., 0., 0.91308894031230825, -0.40776045305957015,
          0., 0.40776045305957015, 0.91308894031230825 ]
   T: !!opencv-matrix
      rows: 3
      cols: 1
      dt: d
      data: [ 0., -1.3, 108.90000000000001 ]
   image_width: 912
   image_height: 1140
cam-a:
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 3900.25, 0., 639.5, 0., 3899.75, 511.25, 0., 0., 1. ]
   distortion_coefficients: !!opencv-matrix
      rows: 1
      cols: 5
      dt: d
      data: [ -0.050000000000000003, 0.02, 0.00020000000000000001,
          -0.0001, 0.001 ]
   R: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 0.70710678118654757, 0., -0.70710678118654746, 0., 1., 0.,
          0.70710678118654746, 0., 0.70710678118654757 ]
   T: !!opencv-matrix
      rows: 3
      cols: 1
      dt: d
      data: [ 0., 0., 110. ]
   image_width: 1280
   image_height: 1024
cam-b:
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: f
      data: [ 3901., 0., 640., 0., 3901., 512., 0., 0., 1. ]
   distortion_coefficients: !!opencv-matrix
      rows: 1
      cols: 8
      dt: f
      data: [ -0.0399999991, 0.00999999978, 9.99999975e-05,
          0.000199999995, 0., 0.00200000009, -0.00100000005,
          0.000500000024 ]
   R: !!opencv-matrix
      rows: 3
      cols: 3
      dt: f
      data: [ 0.707106769, 0., 0.707106769, 0., 1., 0., -0.707106769, 0.,
          0.707106769 ]
   T: !!opencv-matrix
      rows: 3
      cols: 1
      dt: f
      data: [ 0.5, 0.25, 110. ]
   image_width: 1280
   image_height: 1024
