"""Spatial adaptivity (pure NumPy): rectangles, tiles, decisions, and exactness of the prefixes.

The renderer is replaced by an analytic scene sampled at (q + o_k) with per-subpass noise that
depends only on (k, pixel), so a partial render is exactly a crop of the full one - the property
Cycles' border renders have (verified in the Blender tests).
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from addon.core import adaptive as ad
from addon.core.adaptive.estimate import smooth
from addon.core.adaptive.rects import mask_to_rects, merge_rects, plan_cost, plan_rects, split_pieces
from addon.core.adaptive import allocation
from addon.core.adaptive.tiles import PixelStats, TileGrid, VariationMask, dilate
from addon.core import patterns
from addon.core.reconstruct import Accumulator

H, W = 48, 64
K = 16
# The decision mechanics are tested with the fast settings (they stop tiles soonest, so a 16-
# subpass run shows the most); a tile's error can be told from 2 subpasses on, and it must stay
# below the target for `patience` rounds: the earliest a tile can stop.
FAST = dict(patience=2, patience_near=6)
FIRST_STOP = max(ad.DEFAULT_MIN_SUBPASSES, 1 + FAST["patience"])
OFFSETS = patterns.generate("best-candidate", K, seed=0)


def scene_value(x, y):
    """Flat grey with a detailed disc (rings near Nyquist) in the upper right."""
    d = (x - 46.0) ** 2 + (y - 14.0) ** 2
    return np.where(d < 11.0 ** 2, 0.5 + 0.5 * np.sin(d * 0.4), 0.3)


def render(k, rect=(0, 0, W, H), noise=0.0, noisy_rows=None):
    x0, y0, x1, y1 = rect
    ys, xs = np.mgrid[0:H, 0:W]
    ox, oy = OFFSETS[k]
    v = scene_value(xs + ox, ys + oy)
    if noise:
        n = noise * np.random.default_rng(1000 + k).standard_normal((H, W))
        if noisy_rows is not None:
            n[~noisy_rows] = 0.0
        v = v + n
    img = np.repeat(v[..., None], 4, axis=2).astype(np.float32)
    img[..., 3] = 1.0
    return img[y0:y1, x0:x1]


def uniform(n, filt="mitchell", **kw):
    acc = Accumulator(H, W, 4, filt, alpha_channel=3)
    for k in range(n):
        acc.add(render(k, **kw), tuple(OFFSETS[k]))
    return acc.result()


def run_adaptive(settings, filt="mitchell", margin=3, k_max=K, log=None, clock=None, defer=True, **kw):
    reach = ad.filter_reach(Accumulator(1, 1, 1, filt).filter.radius)
    sampler = ad.AdaptiveSampler(H, W, k_max, settings, margin=margin, support=reach)
    sampler.defer_retirement = defer
    aa = ad.AdaptiveAccumulation(Accumulator(H, W, 4, filt, alpha_channel=3), sampler, OFFSETS[:k_max])
    elapsed = 0.0
    while not sampler.done:
        k = sampler.round
        for rect in sampler.plan():
            if log is not None:
                log.append((k, rect, sampler.active.copy()))
            aa.add(k, rect, render(k, rect, **kw))
            if clock is not None:
                elapsed += clock(rect)
        aa.end_round(elapsed)
    return aa


def assert_each_pixel_is_its_uniform_prefix(aa, **render_kw):
    """A pixel that got n subpasses holds the uniform render's value with n subpasses."""
    out, counts = aa.result(), aa.subpass_counts()
    for n in np.unique(counts):
        where = counts == n
        np.testing.assert_allclose(out[where], uniform(n, **render_kw)[where], rtol=0, atol=2e-6)


def tile_pixels(grid, tiles):
    return grid.pixel_mask(tiles)


# -- rectangles -------------------------------------------------------------------------------------
masks = st.integers(0, 2**31 - 1).map(
    lambda seed: np.random.default_rng(seed).random((13, 17)) < np.random.default_rng(seed + 1).random())


@hsettings(max_examples=60, deadline=None)
@given(masks)
def test_mask_to_rects_is_an_exact_disjoint_cover(mask):
    rects = mask_to_rects(mask)
    count = np.zeros(mask.shape, int)
    for x0, y0, x1, y1 in rects:
        assert 0 <= x0 < x1 <= mask.shape[1] and 0 <= y0 < y1 <= mask.shape[0]
        count[y0:y1, x0:x1] += 1
    assert np.array_equal(count, mask.astype(int))
    assert rects == mask_to_rects(mask.copy()), "not deterministic"


def test_mask_to_rects_keeps_a_union_of_squares_to_few_rectangles():
    mask = np.zeros((40, 40), bool)
    mask[5:15, 5:35] = True
    mask[15:30, 20:35] = True
    assert len(mask_to_rects(mask)) == 2
    assert mask_to_rects(np.zeros((3, 3), bool)) == []


@hsettings(max_examples=40, deadline=None)
@given(masks, st.sampled_from(sorted(ad.MERGE_STRATEGIES)), st.sampled_from([0.0, 4.0, 50.0, 1e4]))
def test_every_strategy_covers_the_needed_pixels_and_pieces_add_each_sample_once(mask, strategy, overhead):
    cover = mask_to_rects(mask)  # stands in for the dilated tile rectangles
    plan = plan_rects(mask, cover, strategy, overhead)
    union = np.zeros(mask.shape, bool)
    for x0, y0, x1, y1 in plan:
        union[y0:y1, x0:x1] = True
    assert not (mask & ~union).any()
    if strategy == "regions":
        assert plan == mask_to_rects(mask)
    if strategy == "bbox":
        assert len(plan) <= 1
    if strategy == "auto" and plan:
        worst = min(plan_cost(mask_to_rects(mask), overhead), plan_cost(plan_bbox(mask), overhead))
        assert plan_cost(plan, overhead) <= worst
    count = np.zeros(mask.shape, int)
    for render, pieces in zip(plan, split_pieces(plan, mask.shape)):
        for px0, py0, px1, py1 in pieces:
            assert render[0] <= px0 and render[1] <= py0 and px1 <= render[2] and py1 <= render[3]
            count[py0:py1, px0:px1] += 1
    assert np.array_equal(count, union.astype(int))


def plan_bbox(mask):
    return plan_rects(mask, [], "bbox", 0.0)


def test_auto_prefers_the_whole_frame_unless_a_partial_round_saves_enough():
    mask = np.zeros((40, 40), bool)
    mask[:, :36] = True  # 90 % of the frame
    full = (0, 0, 40, 40)
    assert plan_rects(mask, mask_to_rects(mask), "auto", 0.0, full) == [full]
    mask[:, 20:] = False  # half: worth a partial render
    assert plan_rects(mask, mask_to_rects(mask), "auto", 0.0, full) == [(0, 0, 20, 40)]
    assert plan_rects(mask, mask_to_rects(mask), "regions", 0.0, full) == [(0, 0, 20, 40)]


def test_merging_pays_off_only_when_the_overhead_is_worth_more_than_the_gap():
    a, b = (0, 0, 10, 10), (12, 0, 22, 10)  # a 2-pixel gap, 20 wasted pixels if merged
    assert merge_rects([a, b], overhead_pixels=10.0) == [a, b]
    assert merge_rects([a, b], overhead_pixels=30.0) == [(0, 0, 22, 10)]
    # A box swallows what it contains.
    assert merge_rects([a, b, (5, 2, 8, 4)], overhead_pixels=30.0) == [(0, 0, 22, 10)]


# -- tiles ---------------------------------------------------------------------------------------------
def test_dilate_matches_brute_force():
    rng = np.random.default_rng(3)
    a = rng.random((20, 23))
    for r in (0, 1, 2, 5):
        want = np.array([[a[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].max() for x in range(23)]
                         for y in range(20)])
        assert np.array_equal(dilate(a, r), want)
        assert np.array_equal(dilate(a > 0.9, r), want > 0.9)


def test_tile_grid_sums_and_masks_with_cut_edge_tiles():
    g = TileGrid(30, 41, 8, region=(3, 2, 38, 27))
    assert g.shape == (4, 5) and g.pixels.sum() == 35 * 25
    rng = np.random.default_rng(0)
    v = rng.random((25, 35))
    sums = g.reduce_sum(v)
    for ty in range(4):
        for tx in range(5):
            assert sums[ty, tx] == pytest.approx(v[ty * 8:ty * 8 + 8, tx * 8:tx * 8 + 8].sum())
    tiles = np.zeros(g.shape, bool)
    tiles[1, 2] = True
    mask = g.pixel_mask(tiles, margin=2)
    want = np.zeros((30, 41), bool)
    want[2 + 8 - 2:2 + 16 + 2, 3 + 16 - 2:3 + 24 + 2] = True
    assert np.array_equal(mask, want)
    assert np.array_equal(g.expand(tiles, (14, 6, 30, 20)), g.expand(tiles)[6:20, 14:30])


def test_smooth_matches_brute_force_with_renormalised_edges():
    rng = np.random.default_rng(5)
    a = rng.standard_normal((9, 11, 2))
    k = np.array([0.1, 0.2, 0.4, 0.2, 0.1])
    got = smooth(a, k)
    w = np.outer(k, k)
    for y in range(9):
        for x in range(11):
            num, den = 0.0, 0.0
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    if 0 <= y + dy < 9 and 0 <= x + dx < 11:
                        num = num + w[dy + 2, dx + 2] * a[y + dy, x + dx]
                        den += w[dy + 2, dx + 2]
            np.testing.assert_allclose(got[y, x], num / den, rtol=1e-12)
    zeros = np.zeros((6, 6, 3))
    zeros[0, 0] = 1.0
    out = smooth(zeros, k)
    assert (out[3:, :] == 0).all() and (out[:, 3:] == 0).all(), "exact zeros must stay exact"


def test_pixel_kernel_reaches_every_pixel_the_filter_reads():
    from addon.core import filters

    for name in sorted(filters.FILTERS):
        f = filters.make(name)
        r = ad.filter_reach(f.radius)
        k = ad.pixel_kernel(f, r)
        assert len(k) == 2 * r + 1 and k.sum() == pytest.approx(1.0)
        assert (k > 0).all(), (name, k)  # Mitchell is 0 at distance 2 but still reads it
        assert np.allclose(k, k[::-1])


def test_filter_reach():
    # |q - p| < r + 0.5: box (0.5) reads only its own pixel, Mitchell (2) two on each side.
    assert [ad.filter_reach(r) for r in (0.5, 1.0, 1.5, 2.0, 2.25, 3.0)] == [0, 1, 1, 2, 2, 3]


# -- settings ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    (dict(target_error=0.1, time_budget=5.0), "not several"),
    (dict(noise_threshold=0.01, target_error=0.0), "not several"),
    (dict(noise_threshold=0.0), "noise_threshold=0.0"),
    (dict(noise_threshold=2.0), "noise_threshold=2.0"),
    (dict(noise_threshold=float("inf")), "noise_threshold=inf"),
    (dict(target_error=-1.0), "target_error=-1.0"),
    (dict(target_error=float("nan")), "target_error=nan"),
    (dict(time_budget=0.0), "time_budget=0.0"),
    (dict(time_budget="5"), "time_budget='5'"),
    (dict(tile_size=0), "tile_size=0"),
    (dict(min_subpasses=1), "min_subpasses=1"),
    (dict(patience=0), "patience=0"),
    (dict(patience_near=0), "patience_near=0"),
    (dict(merge="union"), "merge='union'"),
    (dict(overhead_pixels=-3.0), "overhead_pixels=-3.0"),
    (dict(budget=8.0, time_budget=5.0), "not several"),
    (dict(budget=0.5), "budget=0.5 is below one subpass a pixel; the smallest valid budget is 4"),
    (dict(budget=3.0), "budget=3.0 is below the pilot of 4 subpasses .* the smallest valid budget is 4"),
    (dict(budget=3.0, min_subpasses=6), "below the pilot of 6 subpasses .* smallest valid budget is 6"),
    (dict(budget=float("nan")), "budget=nan"),
    (dict(budget=8.0, metric="psnr"), "metric='psnr' is not a budget metric"),
])
def test_bad_settings_name_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        ad.AdaptiveSettings(**kwargs)


def test_default_is_cycles_noise_threshold():
    s = ad.AdaptiveSettings()
    assert s.mode == "noise" and s.noise_threshold == ad.DEFAULT_NOISE_THRESHOLD == 0.01
    assert s.target_error is None and s.stop_value == 0.01
    assert ad.AdaptiveSettings(target_error=0.0).mode == "target"
    assert ad.AdaptiveSettings(**FAST, time_budget=3).mode == "budget"
    # A budget's pilot is larger than the thresholds' first subpasses; the others keep theirs.
    assert ad.AdaptiveSettings(budget=8).min_subpasses == ad.DEFAULT_BUDGET_PILOT == 4
    assert ad.AdaptiveSettings(budget=8, min_subpasses=2).min_subpasses == 2
    assert ad.AdaptiveSettings().min_subpasses == ad.DEFAULT_MIN_SUBPASSES == 2
    assert "budget" not in ad.AdaptiveSettings().to_metadata()  # the other modes' schedule keys stay
    assert ad.AdaptiveSettings(budget=8).to_metadata()["metric"] == "compressed"
    assert ad.overhead_pixels(1e-6) == 2.0 ** round(math.log2(ad.RENDER_OVERHEAD_SECONDS / 1e-6)) and ad.overhead_pixels(0.0) == ad.DEFAULT_OVERHEAD_PIXELS


# -- the decisions, end to end ------------------------------------------------------------------------
def test_noise_free_flat_tiles_stop_at_k0_and_the_image_equals_uniform():
    # The decisions (defer=False): on this small frame a partial round seldom pays, and deferred
    # tiles would rightly keep sampling while the whole frame is rendered anyway.
    aa = run_adaptive(ad.AdaptiveSettings(**FAST, target_error=0.0, tile_size=8), defer=False)
    counts = aa.subpass_counts()
    assert counts.min() == FIRST_STOP and counts.max() == K
    assert (counts == K).mean() < 0.5, "the flat background should have stopped early"
    # Tiles next to the disc keep going: their border pixels read the disc's samples.
    np.testing.assert_array_equal(aa.result(), uniform(K))


@pytest.mark.parametrize("merge", sorted(ad.MERGE_STRATEGIES))
def test_every_pixel_is_the_uniform_prefix_of_its_own_count(merge):
    aa = run_adaptive(ad.AdaptiveSettings(**FAST, target_error=0.015, tile_size=8, merge=merge), noise=0.05)
    counts = aa.subpass_counts()
    out = aa.result()
    seen = np.unique(counts)
    assert len(seen) >= 3, seen  # a real mix of counts, or the test proves nothing
    assert_each_pixel_is_its_uniform_prefix(aa, noise=0.05)
    # Where every tile stayed active to the end, adaptive equals uniform.
    full = counts == K
    assert full.any()
    np.testing.assert_allclose(out[full], uniform(K, noise=0.05)[full], rtol=0, atol=2e-6)


def test_tiles_marked_done_get_no_further_samples():
    log = []
    s = ad.AdaptiveSettings(**FAST, target_error=0.015, tile_size=8, merge="regions")
    aa = run_adaptive(s, noise=0.05, log=log)
    sampler = aa.sampler
    final = sampler.counts
    for k, rect, active in log:
        needed = sampler.grid.pixel_mask(active, sampler.margin)
        x0, y0, x1, y1 = rect
        assert needed[y0:y1, x0:x1].all(), f"round {k} rendered pixels no active tile reads"
        done = sampler.grid.pixel_mask(final <= k)  # tiles retired before round k
        assert not (done[y0:y1, x0:x1] & ~needed[y0:y1, x0:x1]).any()
        assert not (active & (final <= k)).any()
    # And their output stays what it was when they stopped: the uniform prefix of that count.
    assert_each_pixel_is_its_uniform_prefix(aa, noise=0.05)


def test_partial_subpasses_keep_the_accumulator_exact():
    """Subpasses over a region dilated by the reach equal full subpasses inside the region."""
    region = (20, 6, 52, 30)
    m = ad.filter_reach(2.0)
    grown = (region[0] - m, region[1] - m, region[2] + m, region[3] + m)
    full = Accumulator(H, W, 4, "mitchell", alpha_channel=3)
    part = Accumulator(H, W, 4, "mitchell", alpha_channel=3)
    for k in range(8):
        full.add(render(k, noise=0.1), tuple(OFFSETS[k]))
        if k < 2:  # the first subpasses are full, as in an adaptive render
            part.add(render(k, noise=0.1), tuple(OFFSETS[k]))
        else:
            part.add(render(k, grown, noise=0.1), tuple(OFFSETS[k]), region=grown)
    x0, y0, x1, y1 = region
    np.testing.assert_allclose(part.result()[y0:y1, x0:x1], full.result()[y0:y1, x0:x1], rtol=0, atol=1e-6)
    # One pixel less of margin and the edge of the region is no longer exact.
    short = Accumulator(H, W, 4, "mitchell", alpha_channel=3)
    for k in range(8):
        r = (grown[0] + 1, grown[1] + 1, grown[2] - 1, grown[3] - 1)
        short.add(render(k, r, noise=0.1), tuple(OFFSETS[k]), region=r)
    assert np.abs(short.result()[y0:y1, x0:x1] - full.result()[y0:y1, x0:x1]).max() > 1e-3


def test_noise_keeps_noisy_tiles_going_and_lets_quiet_ones_stop():
    rows = np.zeros((H, W), bool)
    rows[:, :24] = True  # the left part is noisy, the flat right part is not
    # The decisions themselves: on this small frame every plan for the tiles still sampling is
    # the whole frame, so with deferral the quiet tiles would (rightly) keep sampling for free.
    settings = ad.AdaptiveSettings(**FAST, target_error=0.01, tile_size=8)
    aa = run_adaptive(settings, noise=0.6, noisy_rows=rows, defer=False)
    counts = aa.subpass_counts()
    assert counts[:, :16].min() == K
    assert (counts[40:, 48:] == FIRST_STOP).all()  # flat, quiet, no busy neighbour tile
    assert (counts[32:48, 32:40] > FIRST_STOP).all()  # quiet, but beside tiles still sampling


def test_a_bigger_target_stops_sooner_and_costs_error():
    work, errors = [], []
    ref = uniform(K, noise=0.05)
    for e in (0.0, 0.01, 0.05, 0.2):
        aa = run_adaptive(ad.AdaptiveSettings(**FAST, target_error=e, tile_size=8), noise=0.05)
        work.append(aa.subpass_counts().sum())
        errors.append(float(np.sqrt(np.mean((aa.result() - ref) ** 2))))
    assert work == sorted(work, reverse=True) and work[0] > work[-1]
    assert errors == sorted(errors) and errors[0] == 0.0


def test_time_budget_stops_in_time_and_spends_it_where_the_error_is():
    per_pixel = 1e-4  # modelled seconds per rendered pixel

    def clock(rect):
        return 0.001 + per_pixel * ad.rect_area(rect)

    full_round = clock((0, 0, W, H))
    budget = 7.5 * full_round
    noisy = np.zeros((H, W), bool)
    noisy[:, W // 2:] = True
    aa = run_adaptive(ad.AdaptiveSettings(time_budget=budget, tile_size=8), noise=0.05, noisy_rows=noisy,
                      clock=clock)
    spent = sum(h.seconds for h in aa.sampler.history)
    assert spent <= budget + full_round
    counts = aa.subpass_counts()
    assert counts.min() >= ad.DEFAULT_BUDGET_PILOT and counts.max() > 8
    # The noisy half got more subpasses than the clean one, whose disc is the same.
    assert counts[:, W // 2:].mean() > 1.5 * counts[:, :W // 2].mean()
    # A budget the pilot alone spends: the pilot still completes (a valid image), then it stops.
    tiny = run_adaptive(ad.AdaptiveSettings(time_budget=0.5 * full_round, tile_size=8), clock=clock)
    assert tiny.subpass_counts().min() == tiny.subpass_counts().max() == ad.DEFAULT_BUDGET_PILOT
    assert tiny.sampler.retirement.pilot_over_budget


def _noisy_half():
    noisy = np.zeros((H, W), bool)
    noisy[:, :W // 4] = True  # a quarter of the frame: where the error is
    return noisy


def test_a_subpass_budget_is_spent_and_spent_where_the_error_is():
    noisy = _noisy_half()
    s = ad.AdaptiveSettings(budget=6.0, tile_size=8, overhead_pixels=0.0)
    aa = run_adaptive(s, noise=0.2, noisy_rows=noisy, k_max=K)
    counts = aa.subpass_counts()
    rendered = sum(h.rendered_pixels for h in aa.sampler.history) / (H * W)
    # Rendered pixel-subpasses (margins included) are the budget, within one round's worth.
    assert 5.0 <= rendered <= 6.0 + 1.0, rendered
    assert counts.min() >= 4 and counts[noisy].mean() > 1.5 * counts[~noisy].mean()
    # Each pixel is still its uniform prefix, and the frame's error is below the uniform render's
    # at the same work (here: noise in a quarter of the frame).
    assert_each_pixel_is_its_uniform_prefix(aa, noise=0.2, noisy_rows=noisy)
    clean = uniform(K)
    mse = float(((aa.result() - clean) ** 2)[..., :3].mean())
    mse_u = float(((uniform(6, noise=0.2, noisy_rows=noisy) - clean) ** 2)[..., :3].mean())
    assert mse < 0.8 * mse_u, (mse, mse_u)


def test_a_budget_above_the_subpasses_is_refused_naming_both():
    with pytest.raises(ValueError, match=r"a budget of 20 mean subpasses exceeds the 16 subpasses a pixel may get \(Subpasses, --subpasses\); give at least 20"):
        ad.AdaptiveSampler(H, W, 16, ad.AdaptiveSettings(budget=20), margin=3)


def test_neyman_allocation_is_sqrt_a_within_the_bounds():
    a = np.array([1.0, 4.0, 16.0, 0.0])
    p = np.full(4, 10.0)
    n = allocation.neyman(a, p, np.array([2.0, 2.0, 2.0, 2.0]), cap=100.0, budget=10.0 * 30)
    assert n[3] == 2.0 and (p * n).sum() == pytest.approx(300.0)
    assert n[1] / n[0] == pytest.approx(2.0, rel=1e-6) and n[2] / n[1] == pytest.approx(2.0, rel=1e-6)
    capped = allocation.neyman(a, p, np.full(4, 2.0), cap=10.0, budget=10.0 * 30)
    assert capped.max() == 10.0 and (p * capped).sum() <= 300.0 + 1e-9
    assert allocation.neyman(a, p, np.full(4, 8.0), cap=10.0, budget=10.0) is None  # 'have' already over


def test_allocate_pays_a_round_only_where_it_is_worth_it_and_shares_unknown_tiles():
    p = np.full(100, 64.0)
    a = np.full(100, 1.0)
    a[0] = 400.0  # one tile with 400 times the others' error
    have = np.full(100, 4.0)
    free, cap_free = allocation.allocate(a, p, have, budget=64 * 100 * 8, k_max=256, round_now=4, round_cost=0)
    dear, cap_dear = allocation.allocate(a, p, have, budget=64 * 100 * 8, k_max=256, round_now=4,
                                         round_cost=64 * 50)
    assert cap_dear < cap_free and free[0] > 4 * dear[0] and dear[0] <= cap_dear and free.max() <= cap_free
    err = lambda n: float((p * a / n).sum())  # noqa: E731
    assert err(free) < err(np.full(100, 8.0)) and err(dear) < err(np.full(100, 8.0))
    a[5] = np.nan
    n, _ = allocation.allocate(a, p, have, budget=64 * 100 * 8, k_max=256, round_now=4, round_cost=0)
    assert n[5] == pytest.approx(8.0)  # the uniform share


def test_replaying_a_schedule_gives_the_same_image_bit_for_bit():
    log = []
    s = ad.AdaptiveSettings(**FAST, target_error=0.015, tile_size=8)
    aa = run_adaptive(s, noise=0.05, log=log)
    rounds = [[] for _ in range(aa.sampler.round)]
    for k, rect, _ in log:
        rounds[k].append(rect)
    sampler = ad.ReplaySampler(H, W, K, s, 3, None, rounds, aa.sampler.counts, support=2)
    again = ad.AdaptiveAccumulation(Accumulator(H, W, 4, "mitchell", alpha_channel=3), sampler, OFFSETS)
    while not sampler.done:
        k = sampler.round
        for rect in sampler.plan():
            again.add(k, rect, render(k, rect, noise=0.05))
        again.end_round()
    np.testing.assert_array_equal(again.result(), aa.result())
    np.testing.assert_array_equal(again.subpass_counts(), aa.subpass_counts())
    with pytest.raises(ValueError, match="does not cover"):
        bad = ad.ReplaySampler(H, W, K, s, 3, None, [[(0, 0, 8, 8)]] + rounds[1:], aa.sampler.counts)
        bad.plan()


def test_rectangles_outside_the_plan_and_incomplete_rounds_are_refused():
    sampler = ad.AdaptiveSampler(H, W, K, ad.AdaptiveSettings(**FAST, tile_size=8), margin=3)
    sampler.plan()
    with pytest.raises(ValueError, match="not in this round's plan"):
        sampler.observe((0, 0, 3, 3), np.zeros((3, 3, 4), np.float32))
    with pytest.raises(ValueError, match="0 of 1 rectangles"):
        sampler.end_round()
    assert "round=0/16" in repr(sampler)


# -- the bookkeeping shortcuts ------------------------------------------------------------------------
@pytest.mark.parametrize("filt,negative", [("mitchell", "keep"), ("lanczos", "compress"), ("box", "clamp"),
                                           ("gaussian", "keep")])
def test_a_windowed_result_is_the_window_of_the_whole_result(filt, negative):
    acc = Accumulator(H, W, 4, filt, negative=negative, alpha_channel=3)
    for k in range(6):
        img = render(k, noise=0.3) * 40.0  # HDR values, so negative lobes ring and clamp
        if k < 2:
            acc.add(img, tuple(OFFSETS[k]))
        else:
            rect = (5 * k, 3, 40 + k, 30)
            acc.add(img[rect[1]:rect[3], rect[0]:rect[2]], tuple(OFFSETS[k]), region=rect)
    whole = acc.result()
    counters = (acc.guard_count, acc.clamp_count, acc.uncovered_count)
    for x0, y0, x1, y1 in [(0, 0, W, H), (3, 4, 17, 9), (50, 30, W, H), (0, 20, 8, 21)]:
        np.testing.assert_array_equal(acc.result(region=(x0, y0, x1, y1)), whole[y0:y1, x0:x1])
    assert (acc.guard_count, acc.clamp_count, acc.uncovered_count) == counters
    with pytest.raises(ValueError, match="region="):
        acc.result(region=(0, 0, W + 1, H))


def test_the_zero_target_flatness_test_is_the_brute_force_one():
    """VariationMask + reduce_any (the fast, sticky path) decide exactly what a brute-force
    "has any pixel within reach ever taken two values" over the stored renders does."""
    s = ad.AdaptiveSampler(H, W, K, ad.AdaptiveSettings(target_error=0.0, tile_size=8), margin=3, support=2)
    assert isinstance(s.estimate.stats, VariationMask)
    seen = []  # (values, mask of pixels the round rendered)
    for k in range(6):
        plan = s.plan()
        img = np.zeros((H, W, 4), np.float32)
        got = np.zeros((H, W), bool)
        for rect in plan:
            part = render(k, rect, noise=0.05, noisy_rows=np.repeat((np.arange(H) < 10)[:, None], W, 1))
            x0, y0, x1, y1 = rect
            img[y0:y1, x0:x1], got[y0:y1, x0:x1] = part, True
            s.observe(rect, part)
        seen.append((img, got))
        s.end_round()
        first = seen[0][0]
        ever = np.zeros((H, W), bool)
        for values, got in seen[1:]:
            ever |= got & np.any(values[..., :3] != first[..., :3], axis=-1)
        varied = dilate(ever, s.estimate.support)
        if k >= 1:
            errors = s.tile_errors()
            assert set(np.unique(errors[s.active])) <= {0.0, np.inf}
            np.testing.assert_array_equal((errors == 0)[s.active], ~s.grid.reduce_any(varied)[s.active])
            # sticky: a tile that varied is marked for good
            assert not (s.estimate.varied_tiles & (errors == 0)).any()
    assert s.estimate.varied_tiles.any() and not s.estimate.varied_tiles.all()


def test_variation_mask_is_sticky_where_the_halves_means_agree():
    """Values a, b, b, a: the halves' means agree after four, the samples never did."""
    m = VariationMask(1, 2, stored=4)
    where = np.ones((1, 2), bool)
    a = np.array([[[0.25, 0.5, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]], np.float32)
    b = a.copy()
    b[0, 0, 1] = 0.75  # pixel 0 changes in G only
    b[0, 1, 3] = 0.0  # pixel 1 changes in alpha only: not colour variation
    for n, v in enumerate([a, b, b, a], start=1):
        m.update(0, 0, v, where, n)
    assert m.varied.tolist() == [[True, False]]
    p = PixelStats(1, 2, stored=4)
    for n, v in enumerate([a, b, b, a], start=1):
        p.update(0, 0, v, where, n)
    assert not np.any(p.difference())  # what the old test would have called flat
    nan = a.copy()
    nan[0, 1, 0] = np.nan
    m.update(0, 0, nan, where, 5)
    assert m.varied.tolist() == [[True, True]]

def test_deferred_retirement_changes_no_decision_only_when_it_takes_effect():
    """With deferral a tile stops no earlier than without, every stop is a uniform prefix, and a
    tile that stopped got no later sample."""
    s = ad.AdaptiveSettings(**FAST, target_error=0.015, tile_size=8, overhead_pixels=1024.0)
    log = []
    now = run_adaptive(s, noise=0.05, defer=False)
    later = run_adaptive(s, noise=0.05, log=log)
    assert (later.sampler.counts >= now.sampler.counts).all()
    assert (later.sampler.counts > now.sampler.counts).any(), "deferral should have kept some tiles going"
    final = later.sampler.counts
    for k, rect, active in log:
        assert not (active & (final <= k)).any()
    assert_each_pixel_is_its_uniform_prefix(later, noise=0.05)


def test_whole_frame_rounds_are_the_uniform_render():
    """The uniform fallback: when no partial round pays, nothing stops, nothing is stored."""
    aa = run_adaptive(ad.AdaptiveSettings(**FAST, target_error=0.0, tile_size=8, overhead_pixels=1e9))
    assert (aa.sampler.counts == K).all() and aa.freezes == 0
    assert all(h.rects == 1 and h.rendered_pixels == H * W for h in aa.sampler.history)
    np.testing.assert_array_equal(aa.result(), uniform(K))


def test_patience_follows_the_frames_own_wake_ups():
    settings = ad.AdaptiveSettings(target_error=0.01, tile_size=4)
    big = ad.AdaptiveSampler(120, 160, K, settings, margin=3)  # 1200 tiles: enough evidence
    small = ad.AdaptiveSampler(H, W, K, settings, margin=3)  # 192 tiles: too few
    for sampler in (big, small):
        sampler.counts[:] = 2
        quiet = np.zeros(sampler.grid.shape)
        for _ in range(2):  # two quiet rounds everywhere, no tile wakes up
            sampler._decide(quiet, 0.0, 0.0)
            sampler.counts += 1
    assert small.retirement.patience_now() == settings.patience  # too few tiles to tell
    assert big.retirement.patience_now() == settings.patience_min
    errors = np.zeros(big.grid.shape)
    errors[0, :5] = 1.0  # five tiles wake up after two quiet rounds: two prove nothing here
    stop = big._decide(errors, 0.0, 0.0)
    assert big.retirement.woke_after == 2 and big.retirement.patience_now() == min(settings.patience, 4)
    assert not stop.any(), "no tile has had 4 quiet rounds yet"
    assert ad.AdaptiveSettings(patience=1).patience_min == 1  # never above the patience asked for


def test_wake_ups_beside_detail_set_the_near_patience_not_the_far_one():
    """A tile next to detail that wakes says the detail reaches in, not that flat areas hide
    features: it lengthens the wait beside detail only."""
    settings = ad.AdaptiveSettings(target_error=0.01, tile_size=4)
    s = ad.AdaptiveSampler(120, 160, K, settings, margin=3)  # 1200 tiles
    s.counts[:] = 2
    errors = np.zeros(s.grid.shape)
    errors[10, 10:30] = 1.0  # a row of detail
    for _ in range(3):
        s._decide(errors, 0.0, 0.0)
        s.counts += 1
    p = s.retirement.patience_now()
    assert p == settings.patience_min and s.retirement.patience_near_now(p) == 6  # 3x, nothing woke
    woken = errors.copy()
    woken[11, 12:18] = 1.0  # tiles just below the detail wake after 3 quiet rounds
    s._decide(woken, 0.0, 0.0)
    assert (s.retirement.woke_after, s.retirement.woke_near_after) == (0, 3)
    assert s.retirement.patience_now() == settings.patience_min  # the flat area is as safe as it was
    assert s.retirement.patience_near_now(s.retirement.patience_now()) == 6  # 3 + 2 = 5 < the 3x prior
    far = woken.copy()
    far[25, 35] = 1.0  # a tile deep in the flat area wakes: that is the far risk
    s._decide(far, 0.0, 0.0)
    assert s.retirement.woke_after == 4 and s.retirement.patience_now() == settings.patience


def test_the_estimate_over_tile_rectangles_is_the_whole_frame_one():
    """tile_errors works on rectangles of candidate tiles, each grown by the support: for every
    tile it estimates, the value equals the same estimate over the whole frame."""
    settings = ad.AdaptiveSettings(**FAST, target_error=0.004, tile_size=4, overhead_pixels=1.0)
    s = ad.AdaptiveSampler(H, W, K, settings, margin=3, support=2)
    noisy = np.zeros((H, W), bool)
    noisy[5:20, 8:30] = noisy[30:44, 40:60] = True  # two noisy blocks apart, the rest flat
    checked, split = 0, False
    for k in range(10):
        for rect in s.plan():
            s.observe(rect, render(k, rect, noise=0.05, noisy_rows=noisy))
        s.end_round()
        want = s.estimate.candidates(s.active, s.last_errors, s.round)
        if not want.any() or s.counts[s.active].min() < 2:
            continue
        errors = s.tile_errors()
        d = smooth(s.estimate.stats.difference(), s.estimate.estimate_kernel) ** 2
        per_pixel = d.sum(axis=-1).astype(np.float64) * (0.25 / d.shape[-1])
        whole = np.sqrt(s.grid.reduce_sum(per_pixel) / s.grid.pixels)
        np.testing.assert_allclose(errors[want], whole[want], rtol=1e-5, atol=1e-9)
        checked += int(want.sum())
        split |= len(mask_to_rects(want)) > 1
    assert checked > 0 and split and not s.active.all()


# -- the noise threshold (Cycles' semantics) -------------------------------------------------------------
def test_noise_threshold_stops_quiet_tiles_and_keeps_noisy_ones():
    quiet = run_adaptive(ad.AdaptiveSettings(**FAST, tile_size=8), noise=0.002)
    loud = run_adaptive(ad.AdaptiveSettings(**FAST, tile_size=8), noise=0.5)
    # Grey 0.3 with 0.002 of noise per subpass is far below 0.01 relative: the flat tiles stop
    # as soon as patience allows; with 0.5 nothing flat gets there in 16 subpasses.
    assert np.median(quiet.subpass_counts()) <= FIRST_STOP + 1
    assert loud.subpass_counts().min() == K
    assert_each_pixel_is_its_uniform_prefix(quiet, noise=0.002)


def estimate_of(images, settings, support=2):
    grid = TileGrid(H, W, 8)
    est = ad.estimate.ErrorEstimate(grid, settings, support)
    for k, img in enumerate(images):
        est.stats.update(0, 0, img, np.ones((H, W), bool), k + 1)
    n = len(images)
    return est.tile_errors(np.ones(grid.shape, bool), np.full(grid.shape, n), np.full(grid.shape, np.inf), 0)


def test_noise_measure_is_relative_to_brightness_like_cycles():
    # Below intensity 1 Cycles divides by sqrt(intensity): a pixel 4x as bright with 2x the noise
    # (Poisson-like) has the same noise value; above 1 it divides by the intensity itself.
    rng = np.random.default_rng(5)
    noise = rng.standard_normal((8, H, W, 1)).astype(np.float32)

    def images(level, sigma):
        out = np.repeat(level + sigma * noise, 4, axis=3)
        out[..., 3] = 1.0
        return list(out)

    s = ad.AdaptiveSettings()
    base = estimate_of(images(0.05, 0.01), s)
    # (float32 means: equal to about 1 %)
    np.testing.assert_allclose(estimate_of(images(0.2, 0.02), s), base, rtol=1e-2)
    np.testing.assert_allclose(estimate_of(images(2.0, 0.2), s), estimate_of(images(4.0, 0.4), s), rtol=1e-2)
    assert (base > 0).all()


def test_noise_measure_matches_cycles_per_pixel_formula_on_a_flat_tile():
    # A box filter (support 0, kernel [1]) makes the filtered image the pixels themselves, so the
    # tile value is the mean of Cycles' per-pixel error over 5: sum|full - half| / sqrt(I) / 5.
    rng = np.random.default_rng(7)
    vals = 0.3 + 0.03 * rng.standard_normal((6, H, W, 1)).astype(np.float32)
    imgs = np.repeat(vals, 4, axis=3)
    imgs[..., 3] = 1.0
    grid = TileGrid(H, W, 8)
    est = ad.estimate.ErrorEstimate(grid, ad.AdaptiveSettings(), 0)
    for k, img in enumerate(imgs):
        est.stats.update(0, 0, img, np.ones((H, W), bool), k + 1)
    got = est.tile_errors(np.ones(grid.shape, bool), np.full(grid.shape, 6), np.full(grid.shape, np.inf), 0)
    full, half = imgs[:, ..., :3].mean(axis=0), imgs[0::2, ..., :3].mean(axis=0)
    e = np.abs(full - half).sum(axis=-1) / (1e-4 + np.sqrt(full.sum(axis=-1))) / 5.0
    mean = e.reshape(H // 8, 8, W // 8, 8).mean(axis=(1, 3))
    # The tile value is the mean, or the worst 3x3 neighbourhood over 3 where that is more.
    assert (got >= mean * (1 - 1e-3)).all() and np.median(got / mean) < 1.5  # float32 means
    assert np.isclose(got, mean, rtol=1e-3).mean() > 0.5


def test_a_sub_pixel_emitter_in_a_flat_tile_keeps_its_tile_sampling():
    # A bright emitter covering a sliver of one pixel, hit by subpass 1's offset and few others:
    # the tile's mean noise stays far below the threshold, its worst neighbourhood does not.
    ox, oy = OFFSETS[1]
    hits = [k for k in range(K) if abs(OFFSETS[k][0] - ox) < 0.12 and abs(OFFSETS[k][1] - oy) < 0.12]
    assert 1 in hits and len(hits) < K // 2

    def images(k, rect=(0, 0, W, H)):
        img = render(k, noise=0.001)
        if k in hits:
            img[30, 12, :3] += 40.0
        x0, y0, x1, y1 = rect
        return img[y0:y1, x0:x1]

    # Default tiles (16 px): the emitter's pixel is 1 of 256.  Measured: its tile got all 16
    # subpasses; the tile mean alone (no worst-neighbourhood term) stopped it after 5.
    sampler = ad.AdaptiveSampler(H, W, K, ad.AdaptiveSettings(**FAST), margin=3, support=2)
    sampler.defer_retirement = False
    while not sampler.done:
        k = sampler.round
        for rect in sampler.plan():
            sampler.observe(rect, images(k, rect))
        sampler.end_round(0.0)
    assert sampler.counts[30 // 16, 12 // 16] == K
    assert sampler.counts.min() < K  # the flat tiles (all beside the emitter or the disc) stop
