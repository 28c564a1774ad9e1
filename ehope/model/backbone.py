"""BEV backbone whose depth follows the route (paper §3.1: "how much to think").

Each stage is a strided 3x3 conv followed by a list of 3x3 conv blocks. The route picks
how many of a stage's blocks run: ``config.blocks[route][stage]``. The paths are nested,
so they share weights: the shallow path is the first blocks of every stage, the medium
path runs those and then more, the deep path runs all of them. One set of parameters
serves all three routes, and only the selected prefix runs (``forward(x, route)``).

Training may mix the paths softly (warm-up, Eq. 1 weights): ``forward_mixed`` runs the
deepest prefix once, reads each route's output where its prefix ends, and feeds the
gate-weighted sum to the next stage. Because the paths are nested this costs one deep
pass, not three.

The neck resamples every stage to ``out_stride`` and concatenates them (SECOND/FPN style),
so the head sees fine detail from the first stage and context from the last.
"""
from __future__ import annotations

import torch
from torch import nn

from ehope.model.config import NUM_ROUTES, BackboneConfig


class ConvBlock(nn.Sequential):
    """3x3 conv → GroupNorm → ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1, groups: int = 8):
        super().__init__(
            nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.GroupNorm(groups, cout),
            nn.ReLU(inplace=True),
        )


class Stage(nn.Module):
    """Strided conv, then up to ``max_blocks`` blocks of which a route runs a prefix."""

    def __init__(self, cin: int, cout: int, stride: int, max_blocks: int, groups: int):
        super().__init__()
        self.down = ConvBlock(cin, cout, stride, groups)
        self.blocks = nn.ModuleList(ConvBlock(cout, cout, 1, groups) for _ in range(max_blocks))

    def forward(self, x: torch.Tensor, num_blocks: int) -> torch.Tensor:
        x = self.down(x)
        for block in self.blocks[:num_blocks]:
            x = block(x)
        return x

    def forward_prefixes(self, x: torch.Tensor, counts: list[int]) -> list[torch.Tensor]:
        """Outputs after ``counts[r]`` blocks for every route r, from one pass."""
        x = self.down(x)
        outs = {0: x}
        for i, block in enumerate(self.blocks[: max(counts)]):
            x = block(x)
            outs[i + 1] = x
        return [outs[c] for c in counts]


class Neck(nn.Module):
    """Resample every stage's output to ``out_stride`` and concatenate."""

    def __init__(self, config: BackboneConfig):
        super().__init__()
        self.resample = nn.ModuleList()
        cumulative = 1
        for c, stride in zip(config.channels, config.strides):
            cumulative *= stride
            out = config.neck_channels
            if cumulative > config.out_stride:
                f = cumulative // config.out_stride
                conv = nn.ConvTranspose2d(c, out, f, stride=f, bias=False)
            elif cumulative < config.out_stride:
                f = config.out_stride // cumulative
                conv = nn.Conv2d(c, out, f, stride=f, bias=False)
            else:
                conv = nn.Conv2d(c, out, 1, bias=False)
            self.resample.append(nn.Sequential(conv, nn.GroupNorm(config.groups, out), nn.ReLU(inplace=True)))
        self.out_channels = config.neck_channels * len(config.channels)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat([m(f) for m, f in zip(self.resample, feats)], dim=1)


class BEVBackbone(nn.Module):
    """Route-dependent-depth 2-D CNN + neck: (B, C_in, ny, nx) → (B, C_out, ny/s, nx/s)."""

    def __init__(self, in_channels: int, config: BackboneConfig):
        super().__init__()
        self.config = config
        self.stages = nn.ModuleList()
        cin = in_channels
        for s, (c, stride) in enumerate(zip(config.channels, config.strides)):
            self.stages.append(Stage(cin, c, stride, config.blocks[-1][s], config.groups))
            cin = c
        self.neck = Neck(config)
        self.out_channels = self.neck.out_channels

    def blocks_of(self, route: int) -> list[int]:
        return list(self.config.blocks[route])

    def forward(self, x: torch.Tensor, route: int) -> torch.Tensor:
        """Run only the selected route's path."""
        if not 0 <= int(route) < NUM_ROUTES:
            raise ValueError(f"BEVBackbone: route must be 0, 1 or 2, got {route}")
        feats = []
        for stage, n in zip(self.stages, self.config.blocks[int(route)]):
            x = stage(x, n)
            feats.append(x)
        return self.neck(feats)

    def forward_mixed(self, x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        """Soft mixture of the three paths, weights ``gate`` (B, 3) (Eq. 1), mixed after every stage."""
        feats = []
        g = gate.to(x.dtype)[:, :, None, None, None]  # (B, 3, 1, 1, 1)
        for s, stage in enumerate(self.stages):
            outs = stage.forward_prefixes(x, [self.config.blocks[r][s] for r in range(NUM_ROUTES)])
            x = (torch.stack(outs, dim=1) * g).sum(dim=1)
            feats.append(x)
        return self.neck(feats)
