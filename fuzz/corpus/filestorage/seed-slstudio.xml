<?xml version="1.0"?>
<opencv_storage>
<Kc type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    3900.25 0. 639.5 0. 3899.75 511.25 0. 0. 1.</data></Kc>
<kc type_id="opencv-matrix">
  <rows>1</rows>
  <cols>5</cols>
  <dt>d</dt>
  <data>
    -0.050000000000000003 0.02 0.00020000000000000001 -0.0001 0.001</data></kc>
<Kp type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    2500. 0. 455.5 0. 2500. 569.5 0. 0. 1.</data></Kp>
<kp type_id="opencv-matrix">
  <rows>1</rows>
  <cols>4</cols>
  <dt>d</dt>
  <data>
    0.010999999999999999 -0.002 0.00029999999999999997 -0.0001</data></kp>
<Rp type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    0.70710678118654757 0. 0.70710678118654746 0.28833018145812095
    0.91308894031230825 -0.28833018145812095 -0.64565138152127188
    0.40776045305957015 0.64565138152127199</data></Rp>
<Tp type_id="opencv-matrix">
  <rows>3</rows>
  <cols>1</cols>
  <dt>d</dt>
  <data>
    -77.781745930520216 30.416319960393302 37.878348032660085</data></Tp>
<cam_error>0.20999999999999999</cam_error>
<proj_error>0.34000000000000002</proj_error>
<stereo_error>0.45000000000000001</stereo_error>
<frameWidth>1280</frameWidth>
<frameHeight>1024</frameHeight>
<screenResX>912</screenResX>
<screenResY>1140</screenResY>
</opencv_storage>
