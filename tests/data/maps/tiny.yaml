# A 4 x 3 map: black top-left and bottom-right pixels, map_saver's unknown grey (205)
# in the second row; see tests/unit/test_static_map.py.
image: tiny.pgm
resolution: 0.5
origin: [-1.0, 2.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
