"""Training losses of section 3.1, each a mean over the batch's valid pixels (pooled: every
valid pixel weighs alike, so an image with more valid pixels weighs more; eq. 3 writes a sum
over pixels, eq. 4 a mean: both are means here, which only rescales the depth term).

* eq. 3: L1 on proximity with per-pixel uncertainty b: |p~ - p| / b + log b
* eq. 4: cross-entropy of the softmax logits against one-hot labels, unknown pixels masked
* KL(q(c | x) || N(0, I)) of each code, divided by the pixel count H x W so that recon + KL is
  the negative ELBO per pixel where every pixel is valid (recon terms are per-valid-pixel means)
* Kendall et al. 2018 task weighting: exp(-s) CE + s with a learnt s for the semantic task
  (the usual implementation; their derivation for a classification task has s / 2);
  depth's task uncertainty is b itself (eq. 3 is that form, per pixel).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def proximity_l1_uncertainty(pred, target, b, valid):
    """Mean over valid pixels of eq. 3. pred/target/b BxHxW, valid BxHxW bool."""
    term = (pred - target).abs() / b + torch.log(b)
    return _masked_mean(term, valid)


def masked_cross_entropy(logits, labels):
    """Eq. 4 over pixels whose label channel is >= 0. logits BxCxHxW, labels BxHxW int64."""
    valid = labels >= 0
    ce = F.cross_entropy(logits, labels.clamp(min=0), reduction="none")
    return _masked_mean(ce, valid)


def kl_standard_normal(mu, logvar):
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over code dimensions, mean over the batch."""
    return (-0.5 * (1 + logvar - mu ** 2 - logvar.exp()).sum(1)).mean()


def _masked_mean(term, valid):
    valid = valid.to(term.dtype)
    return (term * valid).sum() / valid.sum().clamp(min=1.0)


def total_loss(out, prox, valid, labels, semantic_log_var, kl_beta: float,
               zero_code_weight: float = 0.0):
    """(loss, dict of float parts) for one batch of ``SceneCodeNet.forward_train`` output.

    ``zero_code_weight`` > 0 adds the reconstruction loss of the zero-code prediction (present in
    ``out`` as proximity_zero / logits_zero), which makes P0 and S0, the prior-mean prediction
    that factors start from, a good monocular prediction in its own right (not in the paper:
    see the model card).
    """
    l_d = proximity_l1_uncertainty(out["proximity"], prox, out["uncertainty"], valid)
    l_s = masked_cross_entropy(out["logits"], labels)
    loss = l_d + torch.exp(-semantic_log_var) * l_s + semantic_log_var
    parts = {"depth": l_d.detach(), "semantic": l_s.detach()}
    if zero_code_weight > 0 and "proximity_zero" in out:
        z_d = proximity_l1_uncertainty(out["proximity_zero"], prox, out["uncertainty"], valid)
        z_s = masked_cross_entropy(out["logits_zero"], labels)
        loss = loss + zero_code_weight * (z_d + torch.exp(-semantic_log_var) * z_s)
        parts.update(depth_zero=z_d.detach(), semantic_zero=z_s.detach())
    if "mu_d" in out:
        npix = float(prox.shape[-1] * prox.shape[-2])
        kl = (kl_standard_normal(out["mu_d"], out["logvar_d"])
              + kl_standard_normal(out["mu_s"], out["logvar_s"])) / npix
        loss = loss + kl_beta * kl
        parts["kl"] = kl.detach()
    parts["loss"] = loss.detach()
    return loss, {k: float(v) for k, v in parts.items()}
