"""Label-space prior: r = softmax(S0 + Js c) - softmax(S0) per pixel (C rows), on one semantic code.

The zero-code prior (code_prior.py) measures how far a code is from zero; this one measures how
far the *labels* it decodes are from the view's own monocular (zero-code) prediction. In label
fusion a code moved to agree with another view also changes the pixels that no other view sees
(each code entry acts on large regions); with the zero-code prior alone those pixels drift freely
and fusion loses accuracy there (see benchmarks/README.md, label fusion). This factor keeps the
view's unobserved labels where its own prediction put them, so that agreement is bought where
the views overlap. Not in the paper: an option of label fusion (``FusionConfig.label_prior_sigma``).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from scenecode_graph.linear_decoding import softmax

from .base import DenseFactor, DenseResidual, ResidualConfig, Rows
from .semantic import softmax_jvp
from .warp import strided_pixels


class LabelPriorResidual(DenseResidual):
    kind = "label_prior"

    def __init__(self, kf, key_sem, config: Optional[ResidualConfig] = None):
        config = self.begin([key_sem], config, "semantic")
        cs = self.decoder_size(kf, "keyframe", "logits_jacobian")
        c = self.decoder_size(kf, "keyframe", "logits0")
        index, _ = strided_pixels(kf.camera, config.stride)
        super().__init__([key_sem], [cs], len(index), c, config)
        l0, js = self.check_semantic_decoding(kf, "keyframe")
        h, w, _ = l0.shape
        js = js.reshape(h * w, c, -1)
        # sampled once here, not per evaluation (a view where every pixel is sampled)
        self.js = js if len(index) == h * w else js[index]
        self.l0 = l0.reshape(h * w, c)[index]
        self.p0 = softmax(self.l0)

    def prepare(self, variables, jacobians):
        return self.l0 + self.js @ variables[0]

    def rows(self, state, sl, jacobians):
        p = softmax(state[sl])
        weight = np.ones(len(p))
        if not jacobians:
            return Rows(p - self.p0[sl], None, weight)
        return Rows(p - self.p0[sl], [softmax_jvp(p, self.js[sl])], weight)


class LabelPriorFactor(DenseFactor):
    """gtsam.CustomFactor on one semantic code S(i): keep its labels near its zero-code ones."""

    def __init__(self, kf, key_sem, config: Optional[ResidualConfig] = None):
        super().__init__(LabelPriorResidual(kf, key_sem, config))
