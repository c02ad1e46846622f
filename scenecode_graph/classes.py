"""The 13 NYUv2 classes the paper evaluates, in the paper's order; id 0 = unknown.

Label images hold ids 0..13. Networks predict C = 13 logits: channel k is class id k + 1
(unknown is never predicted; it is masked in losses and metrics).
"""
import numpy as np

CLASS_NAMES = (
    "unknown", "bed", "books", "ceiling", "chair", "floor", "furniture", "objects",
    "painting", "sofa", "table", "tv", "wall", "window",
)
UNKNOWN = 0
NUM_CLASSES = 13  # predicted classes (ids 1..13)
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}

# Colours for visualisation (RGB, uint8), id-indexed; unknown is black.
CLASS_COLOURS = np.array([
    (0, 0, 0), (0, 0, 255), (232, 88, 47), (0, 217, 0), (148, 0, 240), (222, 241, 23),
    (255, 205, 205), (0, 223, 228), (106, 135, 204), (116, 28, 41), (240, 35, 235),
    (0, 166, 156), (249, 139, 0), (225, 228, 194),
], dtype=np.uint8)


def ids_to_channels(labels: np.ndarray) -> np.ndarray:
    """Label ids (0..13) to logit channels (-1 for unknown, else 0..12)."""
    return labels.astype(np.int64) - 1


def channels_to_ids(channels: np.ndarray) -> np.ndarray:
    """Logit channel indices (0..12) to label ids (1..13)."""
    return channels.astype(np.int64) + 1


def colourise(labels: np.ndarray) -> np.ndarray:
    """HxW label ids to HxWx3 uint8 colours."""
    return CLASS_COLOURS[np.clip(labels, 0, NUM_CLASSES)]
