"""Synthetic scenes shared by the core matching tests (seeded, drawn with OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np


def panel_grid(shape: tuple[int, int] = (512, 640), *, pitch: tuple[int, int] = (40, 60),
               size: tuple[int, int] = (32, 50), seed: int = 0, hot: int = 200,
               cool: int = 60) -> np.ndarray:
    """A repetitive grid of bright rectangles ('panels') on a textured cool ground, uint8 (H, W).

    Each panel has a slightly different brightness (like the modules' own temperature offsets)
    and the ground carries low-contrast noise, so the scene is periodic but not exactly.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    ground = rng.normal(0.0, 1.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
    img = cool + 12.0 * cv2.resize(ground, (w, h), interpolation=cv2.INTER_CUBIC)
    for y in range(10, h - size[0], pitch[0]):
        for x in range(10, w - size[1], pitch[1]):
            img[y:y + size[0], x:x + size[1]] = hot + rng.normal(0.0, 8.0)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    return np.clip(img, 0, 255).astype(np.uint8)


def textured(shape: tuple[int, int] = (512, 640), seed: int = 0) -> np.ndarray:
    """Blob texture (non-repetitive) for point features, uint8 (H, W)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    img = np.zeros(shape, np.float32)
    for scale, amp in ((4, 40.0), (16, 60.0), (48, 50.0)):
        noise = rng.normal(0.0, 1.0, (h // scale + 1, w // scale + 1)).astype(np.float32)
        img += amp * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(img + 110.0, 0, 255).astype(np.uint8)


def ironbow_like(gray: np.ndarray) -> np.ndarray:
    """A hot -> yellow/red, cool -> blue/purple rendering (RGB uint8) like DJI's ironbow."""
    g = gray.astype(np.float32) / 255.0
    r = np.clip(1.6 * g, 0, 1)
    gr = np.clip(2.0 * g - 0.8, 0, 1)
    b = np.clip(0.9 - 1.3 * np.abs(g - 0.3), 0, 1) * (g < 0.55)
    return (np.stack([r, gr, b], axis=2) * 255).astype(np.uint8)


def warp(img: np.ndarray, h: np.ndarray) -> np.ndarray:
    return cv2.warpPerspective(img, h, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)
