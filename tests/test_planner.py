"""The compiled kernels are their libraries' functions bit for bit: the planner is MCP_Geometric (costs,
tracebacks, paths; the whole window's costs by buckets, its paths by a search that stops where they
end), the dilation is ndimage.binary_dilation."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from skimage.graph import MCP_Geometric

import vfm

ROOT = Path(__file__).resolve().parents[1]


def oracle(costs: np.ndarray, start: tuple[int, int], ends: np.ndarray, first_end: bool):
    """What MCP_Geometric itself finds: its cumulative costs, its traceback array and the MCP object."""
    mcp = MCP_Geometric(costs, fully_connected=True)
    cum, traceback = mcp.find_costs([start], ends=ends.tolist() if len(ends) else None,
                                    find_all_ends=not first_end)
    return cum, traceback, mcp


def assert_same_as_oracle(costs, start, ends=vfm.NO_ENDS, first_end=False, paths=12):
    """plan_costs finds MCP_Geometric's arrays and paths; over a whole window, so do plan_distances (the
    costs) and PlanSearch (the paths, asked in a shuffled order, each searched only as far as it needs)."""
    cum, via = vfm.plan_costs(costs, *start, ends, first_end)
    want_cum, want_via, mcp = oracle(costs, start, ends, first_end)
    assert np.array_equal(cum, want_cum)  # inf where not reached, included
    assert np.array_equal(via, want_via)  # -1 the start, -2 not reached
    reached = np.argwhere(np.isfinite(want_cum))
    chosen = reached[np.linspace(0, len(reached) - 1, min(paths, len(reached))).astype(int)]
    for end in chosen:
        assert np.array_equal(vfm.plan_path(via, int(end[0]), int(end[1])), np.array(mcp.traceback(tuple(end))))
    if len(ends) == 0:
        assert np.array_equal(vfm.plan_distances(np.isinf(costs), *start), want_cum)
        search = vfm.PlanSearch(np.isinf(costs), start)
        for end in np.random.default_rng(len(reached)).permutation(chosen):
            assert np.array_equal(search.path((int(end[0]), int(end[1]))), np.array(mcp.traceback(tuple(end))))


@pytest.fixture(scope="module")
def episode_windows(monkeypatch_module):
    """Every planning window of seeded random-policy episodes of SAM-VFM-SIG, SAM and ST-COM (rooms of
    seed 1), of FRONTIER's own searches (with their ends) and of a 6 m room, as they were asked."""
    calls = []
    real_costs, real_distances = vfm.plan_costs, vfm.plan_distances

    def frontier_search(costs, sr, sc, ends, first_end):
        calls.append((costs.copy(), (sr, sc), ends.copy(), first_end))
        return real_costs(costs, sr, sc, ends, first_end)

    def window_costs(blocked, sr, sc):
        calls.append((np.where(blocked, np.inf, 1.0), (sr, sc), vfm.NO_ENDS, False))
        return real_distances(blocked, sr, sc)

    monkeypatch_module.setattr(vfm, "plan_costs", frontier_search)
    monkeypatch_module.setattr(vfm, "plan_distances", window_costs)
    plan = [("sam-vfm-sig", {}), ("sam", {}), ("st-com", {}), ("frontier", {}), ("sam-vfm-sig", {"shift": "room-6m"})]
    for method, over in plan:
        env = vfm.VfmEnv(vfm.load_config(None, method, over))
        policy = vfm.FrontierPolicy() if method == "frontier" else vfm.random_policy
        rng = np.random.default_rng(0)
        for room in range(3):
            env.reset(seed=1, options={"episode": room})
            for _ in range(40):
                _, _, terminated, truncated, _ = env.step(policy(env, rng))
                if terminated or truncated:
                    break
        env.close()
    monkeypatch_module.undo()
    return calls


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def test_every_window_of_seeded_episodes_plans_as_mcp_geometric_does(episode_windows):
    frontier = [c for c in episode_windows if len(c[2])]
    assert len(episode_windows) >= 450 and len(frontier) >= 40  # the whole window and FRONTIER's stop at an end
    for costs, start, ends, first_end in episode_windows:
        assert_same_as_oracle(costs, start, ends, first_end)


def synthetic_windows():
    """Hand-made windows: a blocked start, walls with one gap, sealed pockets, random clutter."""
    rng = np.random.default_rng(7)
    n = 2 * vfm.PLAN_HALF_PX + 1
    out = []
    blocked_start = np.ones((n, n))
    blocked_start[92, 92] = np.inf
    out.append((blocked_start, (92, 92)))
    for gap in (0, 40, 91, 184):  # a wall across the window with one gap (at its edge, too)
        wall = np.ones((n, n))
        wall[:, 120] = np.inf
        wall[gap, 120] = 1.0
        out.append((wall, (92, 10)))
    pocket = np.ones((n, n))
    pocket[30:60, 30] = pocket[30:60, 60] = pocket[30, 30:61] = pocket[60, 30:61] = np.inf  # a sealed square
    out.append((pocket, (92, 92)))
    out.append((pocket, (45, 45)))  # from inside it
    for density in (0.05, 0.2, 0.35, 0.5):
        for _ in range(30):
            costs = np.where(rng.random((n, n)) < density, np.inf, 1.0)
            start = tuple(int(v) for v in rng.integers(0, n, 2))
            out.append((costs, start))
    small = np.ones((1, 2))
    out.append((small, (0, 1)))
    return out


def test_hand_made_windows_plan_as_mcp_geometric_does():
    windows = synthetic_windows()
    assert len(windows) >= 120
    for costs, start in windows:
        assert_same_as_oracle(costs, start)
    costs, start = windows[-2]
    ends = np.argwhere(np.isfinite(costs))[::997]
    assert_same_as_oracle(costs, start, ends, first_end=True)
    assert_same_as_oracle(costs, start, ends, first_end=False)


def test_a_blocked_start_reaches_nothing_and_the_start_costs_nothing():
    costs = np.ones((5, 5))
    costs[2, 2] = np.inf
    cum, via = vfm.plan_costs(costs, 2, 2, vfm.NO_ENDS, False)
    assert cum[2, 2] == 0 and np.isinf(np.delete(cum.ravel(), 12)).all()
    assert via[2, 2] == -1 and (np.delete(via.ravel(), 12) == -2).all()
    assert np.array_equal(vfm.plan_distances(np.isinf(costs), 2, 2), cum)


def test_a_path_is_searched_only_as_far_as_its_end_and_the_search_goes_on_from_there():
    search = vfm.PlanSearch(np.zeros((41, 41), bool), (20, 20))
    assert len(search.path((20, 23))) == 4
    taken = np.isfinite(search.state[3]).reshape(41, 41)  # the costs of the pixels taken out of the heap so far
    assert 9 <= taken.sum() <= 7 * 7 and taken[20, 23] and not taken[0, 0]
    assert len(search.path((0, 0))) == 21 and np.isfinite(search.state[3]).sum() > 39 * 39
    again = vfm.PlanSearch(np.zeros((41, 41), bool), (20, 20))
    again.take(np.array([[20, 23], [20, 23], [20, 22]]))  # an end asked twice is one end
    assert 9 <= np.isfinite(again.state[3]).sum() <= 7 * 7


def test_the_planner_still_runs_where_its_machine_code_cannot_be_cached(tmp_path):
    """A read-only install (no __pycache__ beside vfm.py, no writable numba cache anywhere): the kernels
    are compiled in memory and plan the same."""
    kit = tmp_path / "kit"
    kit.mkdir()
    shutil.copy(ROOT / "vfm.py", kit / "vfm.py")
    shutil.copytree(ROOT / "configs", kit / "configs")
    (kit / "__pycache__").write_text("a file where the cache folder would go")
    (tmp_path / "not-a-dir").write_text("")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "not-a-dir" / "numba"),
           "XDG_CACHE_HOME": str(tmp_path / "not-a-dir" / "cache"), "PYTHONDONTWRITEBYTECODE": "1"}
    code = ("import numpy as np, vfm\n"
            "costs = np.ones((9, 9)); costs[4, 1:8] = np.inf\n"
            "cum, via = vfm.plan_costs(costs, 0, 4, vfm.NO_ENDS, False)\n"
            "print(vfm.plan_costs._cache.__class__.__name__, round(float(cum[8, 4]), 6), len(vfm.plan_path(via, 8, 4)))")
    done = subprocess.run([sys.executable, "-c", code], cwd=kit, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[0] == "NullCache"  # nothing written, nothing read
    blocked = np.ones((9, 9))
    blocked[4, 1:8] = np.inf
    want_cum, _, mcp = oracle(blocked, (0, 4), vfm.NO_ENDS, False)
    assert done.stdout.split()[1:] == [str(round(float(want_cum[8, 4]), 6)), str(len(mcp.traceback((8, 4))))]
    assert (kit / "__pycache__").is_file()


def test_the_dilations_are_ndimage_s_on_every_mask_shape_and_edge():
    rng = np.random.default_rng(11)
    masks = [np.zeros((5, 5), bool), np.ones((4, 9), bool), np.eye(185, dtype=bool), np.zeros((1, 1), bool)]
    masks += [rng.random(tuple(rng.integers(1, 200, 2))) < rng.uniform(0, 0.4) for _ in range(150)]
    for mask in masks:
        for footprint in (vfm.ROBOT_FOOTPRINT, np.ones((3, 3), bool)):
            assert np.array_equal(vfm.dilate(mask, vfm.run_widths(footprint)), ndimage.binary_dilation(mask, footprint))
    with pytest.raises(ValueError, match="runs about its centre"):
        vfm.run_widths(np.array([[1, 0, 1], [1, 1, 1], [1, 0, 1]], bool))


def test_the_straight_line_rule_is_skimages_line_on_ten_thousand_segments_of_generated_rooms():
    """path_to drives straight where line_pixels finds no blocked pixel, and the idle mask's lines_clear
    asks the same function: both are sound only if it draws skimage.draw.line's pixels, in its order."""
    from skimage.draw import line
    cfg = vfm.load_config(ROOT / "configs" / "smoke.toml", "rand")
    env, rng, checked = vfm.VfmEnv(cfg), np.random.default_rng(0), 0
    for room in range(10):
        env.reset(seed=1, options={"episode": room})
        (sr, sc), size = env.maps.plan.start, env.maps.plan.blocked.shape[0]
        ends = rng.integers(0, size, (1000, 2))
        rows, cols = vfm.line_pixels(sr, sc, ends[:, 0], ends[:, 1])
        for (gr, gc), r, c in zip(ends, rows, cols):
            want_r, want_c = line(sr, sc, int(gr), int(gc))
            n = len(want_r)
            assert np.array_equal(r[:n], want_r) and np.array_equal(c[:n], want_c)
            assert (r[n:] == gr).all() and (c[n:] == gc).all()  # the padding repeats the end
            checked += 1
    env.close()
    assert checked == 10_000
