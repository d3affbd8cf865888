"""The env as other libraries see it: gym.make, rgb_array rendering, vector envs, an SB3 learner."""
import contextlib
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = str(ROOT / "configs" / "smoke.toml")


def test_gym_make_gives_a_configured_env_that_renders_rgb_arrays_and_passes_check_env():
    env = gym.make(vfm.ENV_ID, method="sam", config=SMOKE, overrides={"obstacles_max": 3},
                   render_mode="rgb_array")
    raw = env.unwrapped
    assert isinstance(raw, vfm.VfmEnv) and raw.cfg.method == "sam" and raw.cfg.obstacles_max == 3
    assert env.spec.max_episode_steps is None  # no TimeLimit: the env's own command_budget rules
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, vfm.LOCAL_PX, vfm.LOCAL_PX)  # SAM: no VFM channel
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3 and first.std() > 10
    env.step(env.action_space.sample())
    assert not np.array_equal(env.render(), first)  # the picture follows the episode
    check_env(raw, skip_render_check=False)
    env.close()


def test_gym_make_runs_a_world_to_its_own_command_budget_past_the_papers_500(monkeypatch):
    """A world with a larger budget (a shifted world, --set command_budget) is not cut at the paper's 500
    by a TimeLimit: it ends at its own budget, with its episode record, as eval plays it."""
    seen = vfm.VfmEnv.scan
    monkeypatch.setattr(vfm.VfmEnv, "scan", lambda self: seen(self) and False)  # the target is never seen
    env = gym.make(vfm.ENV_ID, method="rand", config=SMOKE, overrides={"command_budget": 503})
    env.reset(seed=1)
    rng, steps, truncated, terminated, info = np.random.default_rng(0), 0, False, False, {}
    while not (terminated or truncated):
        valid = np.flatnonzero(env.unwrapped.action_mask())
        _, _, terminated, truncated, info = env.step(int(rng.choice(valid)))
        steps += 1
    assert (steps, terminated, truncated) == (503, False, True)
    assert info["episode_record"]["commands"] == 503 and info["episode_record"]["failed"]
    env.close()


def test_render_modes_other_than_rgb_array_are_refused_and_render_needs_a_room():
    with pytest.raises(vfm.KitError, match="rgb_array"):
        gym.make(vfm.ENV_ID, render_mode="human")
    env = vfm.VfmEnv(vfm.load_config(None, "rand"), render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="reset"):
        env.render()
    env.close()
    assert vfm.VfmEnv(vfm.load_config(None, "rand")).render() is None  # no render_mode: nothing drawn


def test_async_vector_env_plays_each_env_in_its_own_process_with_its_own_seed():
    envs = gym.make_vec(vfm.ENV_ID, num_envs=2, vectorization_mode="async", method="st-com", config=SMOKE)
    obs, _ = envs.reset(seed=4)
    assert obs.shape == (2, 4, vfm.LOCAL_PX, vfm.LOCAL_PX)
    for _ in range(5):
        obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
        assert obs.shape[0] == reward.shape[0] == 2 and np.isfinite(reward).all()
    envs.close()
    # env 1 of the vector played room 0 of seed 5, as a lone env reset with seed 5 does
    envs = gym.make_vec(vfm.ENV_ID, num_envs=2, vectorization_mode="async", method="st-com", config=SMOKE)
    vec_obs, _ = envs.reset(seed=4)
    envs.close()
    lone = vfm.make_gym_env("st-com", SMOKE)
    lone_obs, _ = lone.reset(seed=5)
    lone.close()
    assert np.array_equal(vec_obs[1], lone_obs) and not np.array_equal(vec_obs[0], vec_obs[1])


def test_the_readme_stable_baselines3_example_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Use the environment from another library", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    with contextlib.chdir(tmp_path):  # (it saves its model under runs/)
        exec(compile(code, "README example", "exec"), scope)
    assert (tmp_path / "runs" / "sb3-dqn.zip").is_file()
    model = scope["model"]
    assert model.num_timesteps == 300 and model._n_updates > 0  # it learned, not only stepped
    action, _ = model.predict(scope["env"].reset(seed=1)[0], deterministic=True)
    assert 0 <= int(action) < 18
    scope["env"].close()
