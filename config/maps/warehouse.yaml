# nav2_bringup/maps/warehouse.yaml of ros-navigation/navigation2 (commit a3a97043, Apache-2.0, see NOTICE.md);
# changed: the image is warehouse.png, converted losslessly from the original warehouse.pgm.
image: warehouse.png
mode: trinary
resolution: 0.03
origin: [-15.1, -25, 0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.1
