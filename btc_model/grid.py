"""Grid arithmetic shared by the sparse engine, Psi, the ROI head and config validation: the size of a
convolution's output, and the geometry and spatial shapes of Psi's stages (App. D).

Torch-free, so that config.py can check shapes without importing the networks.
"""

from __future__ import annotations

from dataclasses import dataclass

Shape3 = tuple[int, int, int]
# (kernel, stride, padding), each (z, y, x)
Layer = tuple[Shape3, Shape3, Shape3]

# The strided conv that starts each of Psi's stages 2-4 (stage 1 keeps the input grid). Stage 4 keeps z
# unpadded as SECOND does, which takes KITTI's 41 height cells to 5 and, after the output conv, to 2.
STAGE_PADDING: dict[int, Shape3] = {2: (1, 1, 1), 3: (1, 1, 1), 4: (0, 1, 1)}
STAGE_LAYERS: dict[int, Layer] = {i: ((3, 3, 3), (2, 2, 2), p) for i, p in STAGE_PADDING.items()}
# Psi's height-reducing output conv, before the BEV view.
OUT_LAYER: Layer = ((3, 1, 1), (2, 1, 1), (0, 0, 0))
# The sparse grid is one cell taller than the voxels, as SECOND's and the released code's (sparse_shape = grid
# size + [1, 0, 0]): KITTI's 40 voxel layers make 41 cells, so that stage 4 keeps 5 height cells (f_geo's
# 400 x 352 x 5, App. D) and the BEV map two height slices. With 40 cells stage 4 would have 4 and the BEV map one.
EMPTY_TOP_CELLS = 1
# Psi down-samples x and y by this (three stride-2 stages); the RPN runs at that resolution.
BACKBONE_STRIDE = 8


def conv_output_size(n: int, kernel: int, stride: int, padding: int) -> int:
    """Output cells of a conv (or pool) window along one axis; < 1 when the window does not fit."""
    return (n + 2 * padding - kernel) // stride + 1


def layer_output_shape(in_shape: Shape3, layer: Layer) -> Shape3:
    kernel, stride, padding = layer
    return tuple(conv_output_size(*a) for a in zip(in_shape, kernel, stride, padding))  # type: ignore[return-value]


@dataclass(frozen=True)
class PsiShapes:
    """Spatial shapes (z, y, x) of Psi's four stage outputs (strides 1, 2, 4, 8) and of its output conv.
    An entry below 1 means the input grid is too small for that layer."""

    stages: tuple[Shape3, Shape3, Shape3, Shape3]
    out: Shape3

    @classmethod
    def of(cls, input_shape: Shape3) -> PsiShapes:
        shapes = [tuple(input_shape)]
        for i in (2, 3, 4):
            shapes.append(layer_output_shape(shapes[-1], STAGE_LAYERS[i]))
        return cls(tuple(shapes), layer_output_shape(shapes[-1], OUT_LAYER))  # type: ignore[arg-type]
