# nav2_bringup/maps/depot.yaml of ros-navigation/navigation2 (commit a3a97043, Apache-2.0, see NOTICE.md);
# changed: the image is depot.png, converted losslessly from the original depot.pgm.
image: depot.png
mode: trinary
resolution: 0.05
origin: [0.0, 0.0, 0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.25
