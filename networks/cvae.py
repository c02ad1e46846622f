"""The multitask CVAE of the paper (Fig. 2): U-net on a ResNet, two RefineNet decoders, two
recognition models and two linear decoders; code size 0 gives the discriminative baseline.

Inputs: rgb Bx3xHxW in [0, 1]. Outputs (``forward``): proximity BxHxW (linear in the depth
code, not squashed), logits BxCxHxW (linear in the semantic code), uncertainty b BxHxW > 0
(from the depth branch, independent of the code) and the codes' means / log-variances.
"""
from __future__ import annotations

from typing import Dict, Optional

import torch
import torch.nn.functional as F
from torch import nn

from scenecode_graph.errors import ModelError

from .config import NetworkConfig
from .linear_decoder import LinearDecoder
from .recognition import RecognitionEncoder
from .refinenet import RefineNetDecoder
from .resnet import ResNet

RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


class SceneCodeNet(nn.Module):
    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        c, k = config.decoder_width, config.code_size
        self.backbone = ResNet(config.backbone)
        self.depth_decoder = RefineNetDecoder(self.backbone.channels, c)
        self.semantic_decoder = RefineNetDecoder(self.backbone.channels, c)
        self.depth_head = LinearDecoder(c, k, 1)
        self.semantic_head = LinearDecoder(c, k, config.num_classes)
        self.uncertainty_head = nn.Conv2d(c, 1, 3, 1, 1)
        if k > 0:
            self.depth_encoder = RecognitionEncoder(1, k, config.recognition_width)
            self.semantic_encoder = RecognitionEncoder(config.num_classes, k,
                                                       config.recognition_width)
        # Kendall et al. 2018: learnt log-variance of the semantic task; the depth task's
        # uncertainty is the per-pixel b of eq. 3 (the same form, per pixel).
        self.semantic_log_var = nn.Parameter(torch.zeros(()))
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1))
        self.reset_parameters()

    def reset_parameters(self):
        """He initialisation (He et al. 2015) for every conv and linear layer."""
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # the heads have no nonlinearity after them: start them small, at mid-range proximity
        # (depth = a) and uniform class probabilities, rather than wherever He init lands
        for head in (self.depth_head, self.semantic_head, self.uncertainty_head):
            conv = head.conv if isinstance(head, LinearDecoder) else head
            conv.weight.data.mul_(0.01)
        nn.init.constant_(self.depth_head.conv.bias, 0.5)

    @property
    def code_size(self) -> int:
        return self.config.code_size

    def check_input(self, rgb: torch.Tensor):
        want = (self.config.height, self.config.width)
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ModelError(f"rgb batch must be Bx3xHxW, got shape {tuple(rgb.shape)}")
        if tuple(rgb.shape[-2:]) != want:
            raise ModelError(f"image is {rgb.shape[-1]}x{rgb.shape[-2]} but the model takes "
                             f"{want[1]}x{want[0]} (resize the frames first)")

    def features(self, rgb: torch.Tensor):
        """Image-conditioned parts: (depth features, semantic features, uncertainty b)."""
        self.check_input(rgb)
        feats = self.backbone((rgb - self.rgb_mean) / self.rgb_std)
        fd = self.depth_decoder(feats)
        fs = self.semantic_decoder(feats)
        b = F.softplus(self.uncertainty_head(fd))
        b = F.interpolate(b, size=rgb.shape[-2:], mode="bilinear", align_corners=False)
        return fd, fs, b[:, 0] + self.config.uncertainty_eps

    def encode(self, prox: torch.Tensor, labels: torch.Tensor):
        """Recognition models. prox BxHxW (0 where invalid), labels BxHxW channel ids (-1 =
        unknown). Returns (mu_d, logvar_d, mu_s, logvar_s), each BxK."""
        if self.code_size == 0:
            raise ModelError("a code-size-0 (discriminative) model has no recognition models")
        onehot = F.one_hot(labels.clamp(min=0), self.config.num_classes).permute(0, 3, 1, 2)
        onehot = onehot.to(prox.dtype) * (labels >= 0)[:, None].to(prox.dtype)
        mu_d, lv_d = self.depth_encoder(prox[:, None])
        mu_s, lv_s = self.semantic_encoder(onehot)
        return mu_d, lv_d, mu_s, lv_s

    def decode(self, fd, fs, code_d, code_s, size):
        prox = self.depth_head(fd, code_d, size)[:, 0]
        logits = self.semantic_head(fs, code_s, size)
        return prox, logits

    def zero_code(self, batch: int, ref: torch.Tensor):
        return ref.new_zeros(batch, self.code_size)

    def forward(self, rgb, code_d: Optional[torch.Tensor] = None,
                code_s: Optional[torch.Tensor] = None, *targets,
                train: bool = False, **options) -> Dict[str, torch.Tensor]:
        """Predictions for given codes (zero codes where None).

        ``train=True`` is ``forward_train(rgb, code_d, code_s, *targets)`` (prox, labels,
        noise_d, noise_s): DistributedDataParallel only synchronises gradients through forward.
        """
        if train:
            return self.forward_train(rgb, code_d, code_s, *targets, **options)
        fd, fs, b = self.features(rgb)
        zero = self.zero_code(rgb.shape[0], rgb)
        prox, logits = self.decode(fd, fs, zero if code_d is None else code_d,
                                   zero if code_s is None else code_s, rgb.shape[-2:])
        return {"proximity": prox, "logits": logits, "uncertainty": b}

    def forward_train(self, rgb, prox, labels, noise_d=None, noise_s=None, zero_code=False):
        """Training pass: encode the targets, sample codes (reparameterisation) and decode;
        with ``zero_code`` also decode the zero code (for ``TrainConfig.zero_code_weight``).

        ``noise_d``/``noise_s`` are the standard-normal draws (BxK), passed in so a run is
        reproducible from its step number alone; None decodes the means.
        """
        fd, fs, b = self.features(rgb)
        out = {"uncertainty": b}
        if self.code_size == 0:
            zero = self.zero_code(rgb.shape[0], rgb)
            out["proximity"], out["logits"] = self.decode(fd, fs, zero, zero, rgb.shape[-2:])
            return out
        mu_d, lv_d, mu_s, lv_s = self.encode(prox, labels)
        cd = mu_d if noise_d is None else mu_d + torch.exp(0.5 * lv_d) * noise_d
        cs = mu_s if noise_s is None else mu_s + torch.exp(0.5 * lv_s) * noise_s
        out["proximity"], out["logits"] = self.decode(fd, fs, cd, cs, rgb.shape[-2:])
        out.update(mu_d=mu_d, logvar_d=lv_d, mu_s=mu_s, logvar_s=lv_s)
        if zero_code:  # the prior-mean prediction too (the image features are shared)
            zero = self.zero_code(rgb.shape[0], rgb)
            out["proximity_zero"], out["logits_zero"] = self.decode(fd, fs, zero, zero,
                                                                    rgb.shape[-2:])
        return out

    @torch.no_grad()
    def linearise(self, rgb):
        """(P0 BxHxW, Jp BxHxWxK, S0 BxCxHxW, Js BxCxHxWxK, b BxHxW): the exact affine maps.

        Always in eval mode (batch normalisation from its running statistics, which stay as
        they are), so each image's maps do not depend on the batch; the caller's mode is
        restored."""
        was_training = self.training
        self.eval()
        try:
            fd, fs, b = self.features(rgb)
            size = rgb.shape[-2:]
            p0, jp = self.depth_head.affine(fd, size)
            s0, js = self.semantic_head.affine(fs, size)
        finally:
            self.train(was_training)
        return p0[:, 0], jp[:, 0], s0, js, b
