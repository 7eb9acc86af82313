"""The paper's visual torso's layout (SPEC section 1) and the pixels its first convolution reads,
in NumPy alone: the image suites (`camrl_jax.envs.atari`) reduce their frames with it without
importing the networks (`camrl_jax.nets`, which builds the torso)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# The paper's visual torso (SPEC section 1): (kernel, stride) of its two convolutions.
CONV_LAYERS = (((3, 4), (12, 16)), ((3, 4), (3, 4)))


def first_conv_pixels(frame_shape: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the only pixels the first convolution reads.

    With kernel (3, 4) and stride (12, 16) (no padding) it reads the top-left 3x4 corner of
    every 12x16 block and nothing else: on a 210x160 frame, rows `12 i + {0, 1, 2}` (i < 18) and
    columns `16 j + {0, .., 3}` (j < 10), 1/16 of the pixels. `frame[rows][:, cols]` (54x40)
    with a stride equal to the kernel gives exactly the same features (`ConvTorso(prestrided=
    True)`), so image suites can send and store only these pixels.
    """
    (kh, kw), (sh, sw) = CONV_LAYERS[0]
    height, width = frame_shape[:2]
    rows = (np.arange((height - kh) // sh + 1)[:, None] * sh + np.arange(kh)).ravel()
    cols = (np.arange((width - kw) // sw + 1)[:, None] * sw + np.arange(kw)).ravel()
    return rows, cols
