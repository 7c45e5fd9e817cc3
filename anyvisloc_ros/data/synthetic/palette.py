"""Colours and materials of the town: roof, wall and car palettes, crops by season, ground materials
(summer, autumn) and the per-mode light."""
from __future__ import annotations

import numpy as np

TILES = [(168, 78, 52), (150, 70, 48), (185, 98, 62), (122, 64, 46), (92, 62, 52), (72, 72, 78),
          (58, 61, 68), (112, 112, 118), (136, 62, 52), (160, 120, 90)]
METAL = [(82, 112, 92), (96, 101, 110), (152, 154, 158), (62, 82, 112), (132, 52, 46), (175, 175, 170)]
FLAT = [(152, 150, 144), (178, 175, 168), (122, 120, 117), (98, 98, 101), (192, 190, 182), (138, 130, 116)]
PLASTER = [(236, 231, 216), (226, 214, 188), (240, 224, 178), (221, 190, 160), (212, 216, 221),
            (231, 201, 186), (201, 211, 191)]
BRICK = [(150, 72, 56), (170, 92, 66), (131, 61, 50), (181, 112, 82)]
TIMBER = [(142, 102, 72), (171, 131, 92)]
GLASS = [(92, 122, 142), (72, 92, 112), (122, 142, 152)]
CONCRETE = [(176, 172, 165), (151, 151, 151), (201, 196, 186)]
METALWALL = [(181, 186, 191), (141, 151, 161), (122, 142, 132)]
CAR_COLOURS = np.array([(226, 226, 222), (30, 30, 34), (170, 172, 176), (96, 98, 102), (40, 62, 122),
                         (162, 32, 30), (30, 40, 72), (42, 82, 52), (192, 176, 142), (212, 182, 42)])
CAR_P = np.array([22, 18, 16, 14, 8, 8, 5, 3, 4, 2], float)
# crop colour, inter-row colour
CROPS = {
    'green': ((78, 118, 44), (62, 92, 40)), 'young': ((92, 128, 52), (128, 104, 76)),
    'ploughed': ((114, 88, 66), (84, 64, 48)), 'wheat': ((198, 174, 102), (168, 146, 86)),
    'stubble': ((186, 170, 124), (150, 132, 96)), 'rapeseed': ((214, 198, 72), (150, 160, 60)),
    'grass': ((102, 134, 60), (88, 118, 52)),
}
NEXT_SEASON = {'green': 'wheat', 'young': 'green', 'ploughed': 'young', 'wheat': 'stubble',
                'stubble': 'ploughed', 'rapeseed': 'green', 'grass': 'grass'}

AREA_ORDER = ('lawn', 'forest_floor', 'yard_dirt', 'sand', 'paved', 'asphalt_lot', 'driveway')
# summer colour, autumn colour
MATERIALS = {
    'meadow': ((88, 110, 52), (126, 120, 70)), 'meadow_dry': ((150, 138, 88), (164, 144, 96)),
    'lawn': ((84, 116, 54), (112, 120, 62)), 'forest_floor': ((62, 64, 42), (86, 74, 48)),
    'yard_dirt': ((134, 118, 94),) * 2, 'sand': ((198, 182, 142),) * 2, 'paved': ((168, 164, 154),) * 2,
    'asphalt': ((84, 84, 87),) * 2, 'asphalt_lot': ((100, 100, 102),) * 2, 'driveway': ((150, 146, 140),) * 2,
    'sidewalk': ((176, 172, 164),) * 2, 'curb': ((208, 206, 199),) * 2, 'track': ((148, 126, 94),) * 2,
    'path': ((178, 166, 140),) * 2, 'bank': ((140, 128, 100),) * 2, 'water': ((44, 70, 80), (50, 74, 82)),
    'pool': ((82, 176, 206),) * 2, 'pool_rim': ((216, 213, 206),) * 2, 'hedge': ((44, 80, 38), (96, 98, 48)),
    'fence': ((120, 102, 82),) * 2, 'paint': ((236, 236, 230),) * 2,
}
LIGHT = {   # ambient, direct (RGB): the satellite scene is hazier, its shadows less deep
    'aerial': ((0.36, 0.40, 0.48), (0.70, 0.66, 0.58)),
    'satellite': ((0.44, 0.46, 0.52), (0.60, 0.58, 0.53)),
}
HAZE = np.array([170, 176, 186], np.float32)


__all__ = ['TILES', 'METAL', 'FLAT', 'PLASTER', 'BRICK', 'TIMBER', 'GLASS', 'CONCRETE', 'METALWALL',
           'CAR_COLOURS', 'CAR_P', 'CROPS', 'NEXT_SEASON', 'AREA_ORDER', 'MATERIALS', 'LIGHT', 'HAZE']
