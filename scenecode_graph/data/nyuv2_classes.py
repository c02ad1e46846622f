"""NYUv2's 894 raw label names to the 13 classes of the paper (Couprie et al. / Eigen & Fergus).

The standard mapping goes in two steps: raw 894 ids -> the 40 classes of Gupta et al. (CVPR 2013,
``classMapping40.mat``) -> 13 classes (``class13Mapping.mat``). The second step is the table
``NYU40_TO_13`` below, identical to the one published with SceneNet RGB-D and the nyuv2-meta-data
repository. The first step is a MATLAB file we cannot ship or read here (no scipy), so this
module maps the raw classes **by name** (the labelled ``.mat`` stores the 894 names in ``names``):

* each of the 37 named NYU40 classes takes the raw names equal to it plus the obvious synonyms in
  ``NAME_TO_40`` (exact for the 37 names themselves; the synonyms are our reading of Gupta's
  table, where we cannot be sure: 'book', 'shelf', 'tv', 'picture frame', 'poster', 'painting',
  'kitchen cabinet', 'bookcase', 'end table', 'side table', 'coffee table', 'computer desk');
* the raw names in ``OTHER_FURNITURE`` go to NYU40 'otherfurniture' (-> furniture); this list is
  a best guess, not the official table;
* every other raw name goes to 'otherprop' (-> objects), which is where the official table puts
  the great majority of the 894 small-object classes; 'otherstructure' also maps to objects, so
  a structure name missing here still gets the right 13-class id.
Raw id 0 (unlabelled) is 0 = unknown. For exact agreement with published numbers, pass the
official table as ``label_map`` to ``NYUv2Source`` (a text file of ``raw_id nyu13_id`` lines or
an array indexed by raw id).
"""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np

from ..classes import CLASS_ID

NYU40_NAMES = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror",
    "floor mat", "clothes", "ceiling", "books", "refridgerator", "television", "paper", "towel",
    "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)
# NYU40 id (1..40, index 0 = unlabelled) -> NYU13 id (classes.CLASS_NAMES order).
NYU40_TO_13 = np.array([0, 12, 5, 6, 1, 4, 9, 10, 12, 13, 6, 8, 6, 13, 10, 6, 13, 6, 7, 7, 5, 7,
                        3, 2, 6, 11, 7, 7, 7, 7, 7, 7, 6, 7, 7, 7, 7, 7, 7, 6, 7], dtype=np.uint8)

NAME_TO_40: Dict[str, str] = {n: n for n in NYU40_NAMES[:37]}
NAME_TO_40.update({
    "refrigerator": "refridgerator", "fridge": "refridgerator", "tv": "television",
    "book": "books", "shelf": "shelves", "bookcase": "bookshelf", "picture frame": "picture",
    "poster": "picture", "painting": "picture", "kitchen cabinet": "cabinet",
    "end table": "table", "side table": "table", "coffee table": "table",
    "computer desk": "desk", "nightstand": "night stand", "bath tub": "bathtub",
    "white board": "whiteboard", "floor mat": "floor mat", "rug": "floor mat",
    "window blind": "blinds",
})
OTHER_FURNITURE = frozenset({
    "stool", "bench", "ottoman", "chest", "crib", "cart", "piano", "stand", "wardrobe", "futon",
    "rack", "tv stand", "cabinet drawer", "filing cabinet", "drawer", "headboard", "bunk bed",
    "chest of drawers", "closet", "armoire", "island", "vanity", "footrest", "hutch",
})


def raw_name_to_13(name: str) -> int:
    """13-class id of one raw NYUv2 label name (see the module docstring for the rules)."""
    key = " ".join(name.strip().lower().replace("_", " ").split())
    if key in NAME_TO_40:
        return int(NYU40_TO_13[NYU40_NAMES.index(NAME_TO_40[key]) + 1])
    if key in OTHER_FURNITURE:
        return CLASS_ID["furniture"]
    return CLASS_ID["objects"]


def raw_names_to_13(names: Sequence[str]) -> np.ndarray:
    """Lookup table indexed by raw id (0 = unlabelled, i = names[i-1]) -> 13-class id."""
    table = np.zeros(len(names) + 1, dtype=np.uint8)
    table[1:] = [raw_name_to_13(n) for n in names]
    return table
