"""Random subpasses for the accumulator tests: full frames and regions of HDR-ish values."""
import numpy as np


def random_subpasses(seed, shape, K, nan_row):
    """K subpasses of ``shape`` (H, W, C): every third one a random region, values 0 to 1e4, a NaN
    in subpass 1 (row ``nan_row``, column 4: a rejected sample, the weight sums go dense) and an
    Inf in subpass 4; each as (image, offset, region or None)."""
    H, W, C = shape
    rng = np.random.default_rng(seed)
    subs = []
    for k in range(K):
        region = None
        if k % 3 == 2:
            x0, y0 = int(rng.integers(0, W - 3)), int(rng.integers(0, H - 3))
            region = (x0, y0, int(rng.integers(x0 + 1, W + 1)), int(rng.integers(y0 + 1, H + 1)))
        h, w = (H, W) if region is None else (region[3] - region[1], region[2] - region[0])
        image = (rng.random((h, w, C)) * 10.0 ** rng.integers(0, 5, (h, w, 1))).astype(np.float32)
        if k == 1:
            image[nan_row, 4, 0] = np.nan
        if k == 4:
            image[0, 0, 2] = np.inf
        subs.append((image, (float(rng.random()), float(rng.random())), region))
    return subs
