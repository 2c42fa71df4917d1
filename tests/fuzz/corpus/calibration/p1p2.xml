<?xml version="1.0"?>
<opencv_storage>
<P1 type_id="opencv-matrix">
  <rows>3</rows><cols>4</cols><dt>d</dt>
  <data>451. 0. 320. 0. 0. 451. 240. 0. 0. 0. 1. 0.</data></P1>
<P2 type_id="opencv-matrix">
  <rows>3</rows><cols>4</cols><dt>d</dt>
  <data>451. 0. 320. -33.825 0. 451. 240. 0. 0. 0. 1. 0.</data></P2>
</opencv_storage>
