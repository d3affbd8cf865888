"""Q-networks, the double-DQN update, replay, checkpoints and exact resume."""
import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

import vfm
from conftest import train_log_without_clock

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"


def smoke(method: str = "sam-vfm-sig", **over) -> vfm.Config:
    return vfm.load_config(SMOKE, method, over)


@pytest.mark.parametrize("method,n", [("sam-vfm-sig", 16384), ("sam", 16384), ("st-com", 18)])
@pytest.mark.parametrize("px", [32, 128])
def test_output_shapes(method, n, px):
    cfg = smoke(method, net_input_px=px)
    net = vfm.build_qnet(cfg)
    out = net(torch.rand(2, cfg.channels, 128, 128))
    assert out.shape == (2, n) and torch.isfinite(out).all()


def test_the_action_space_picks_the_head_not_its_size():
    """A steering net with as many headings as a Q-map has pixels still pools into a linear head."""
    cfg = smoke("st-com", steering_directions=vfm.LOCAL_PX * vfm.LOCAL_PX)
    net = vfm.build_qnet(cfg)
    assert not net.spatial and hasattr(net, "fc") and not hasattr(net, "head")
    assert net(torch.rand(1, cfg.channels, 128, 128)).shape == (1, cfg.n_actions)


def _resnet18_conv_params(c_in: int, w: int) -> int:
    """Conv weights of ResNet-18 (no BN, no biases) with stage widths w, 2w, 4w, 8w."""
    total = c_in * w * 49
    c = w
    for mult in (1, 2, 4, 8):
        cout = w * mult
        total += c * cout * 9 + cout * cout * 9 + (c * cout if c != cout else 0)  # first block
        total += 2 * cout * cout * 9  # second block
        c = cout
    return total


def test_paper_network_parameter_count():
    cfg = vfm.load_config(None, "sam-vfm-sig")
    net = vfm.build_qnet(cfg)
    n = sum(p.numel() for p in net.parameters())
    head = (512 * 128 + 128) + (128 * 32 + 32) + (32 + 1)  # 1x1 convs with biases
    assert n == _resnet18_conv_params(4, 64) + head == 11_239_873
    # torchvision's resnet18 counts 11.69 M with its batch norms and 1000-way fc, which we drop
    stcom = vfm.build_qnet(vfm.load_config(None, "st-com"))
    assert sum(p.numel() for p in stcom.parameters()) == _resnet18_conv_params(4, 64) + 512 * 18 + 18
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert all(m.bias is None for m in net.backbone.modules() if isinstance(m, torch.nn.Conv2d))


def test_double_dqn_target_on_a_hand_made_batch():
    q2_online = torch.tensor([[1.0, 5.0, 3.0], [2.0, 0.0, 1.0]])
    q2_target = torch.tensor([[10.0, 20.0, 30.0], [7.0, 8.0, 9.0]])
    reward = torch.tensor([1.0, -2.0])
    discount = torch.tensor([0.99 ** 2, 0.0])  # 0.5 m travelled; a terminal
    y = vfm.double_dqn_targets(q2_online, q2_target, reward, discount, None)
    # the online net picks a' = 1 in row 0; the target net's value of it (20) is used, not its max (30)
    assert torch.allclose(y, torch.tensor([1.0 + 0.99 ** 2 * 20.0, -2.0]))
    valid = torch.tensor([[True, False, True], [True, True, True]])  # action 1 invalid in row 0
    y = vfm.double_dqn_targets(q2_online, q2_target, reward, discount, valid)
    assert torch.allclose(y, torch.tensor([1.0 + 0.99 ** 2 * 30.0, -2.0]))


def test_every_command_is_discounted_even_a_turn_on_the_spot():
    moved = np.array([0.0, 0.25, 0.5, 0.3], np.float32)  # a turn on the spot, 0.25 m, 0.5 m, a terminal
    terminal = np.array([False, False, False, True])
    per_command = vfm.step_discount(smoke(), moved, terminal)
    assert np.allclose(per_command, [0.99, 0.99, 0.99, 0.0])  # the paper's equations: gamma per command
    per_metre = vfm.step_discount(smoke(discount_by="distance"), moved, terminal)
    assert np.allclose(per_metre, [1.0, 0.99, 0.99 ** 2, 0.0])  # the authors' code: a turn is free
    # why the paper's reading is the default: with discount 1, a loop of turns that each cost p has
    # Q = -p + Q, which no finite value satisfies; with 0.99 it settles at -p / (1 - 0.99)
    q, p = 0.0, 1.0
    for _ in range(3000):
        q = -p + per_command[0] * q
    assert abs(q - (-p / (1 - 0.99))) < 1e-3


@pytest.mark.parametrize("profile, method", [("smoke", "sam-vfm-sig"), ("cpu", "sam-vfm-sig"), ("cpu", "st-com")])
def test_replay_holds_what_the_network_eats(profile, method):
    cfg = vfm.load_config(vfm.CONFIG_DIR / f"{profile}.toml", method)
    env = vfm.VfmEnv(cfg)
    obs, _ = env.reset(seed=1)
    replay = vfm.Replay(10, cfg)
    mask = env.action_mask()
    k = replay.add_state(obs, mask)
    env.close()
    stored = replay.states(np.array([k]), torch.device("cpu"))
    encoded = vfm.encode_states(obs[None], cfg, torch.device("cpu"))
    # bit for bit what encoding the observation gives, in the first conv's dtype and layout
    assert stored.dtype == encoded.dtype == vfm.input_dtype(cfg)
    assert stored.shape == (1, cfg.channels, cfg.net_input_px, cfg.net_input_px)
    assert stored.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(stored, encoded)
    assert np.array_equal(replay.masks(np.array([k]))[0], mask)  # spatial pixels or steering headings


def test_a_method_table_in_a_profile_applies_to_that_method_only(tmp_path):
    profile = tmp_path / "p.toml"
    profile.write_text("total_updates = 2000\n\n[st-com]\ntotal_updates = 3000\n")
    assert vfm.load_config(profile, "st-com").total_updates == 3000
    assert vfm.load_config(profile, "sam").total_updates == 2000
    assert vfm.load_config(profile, "st-com", {"total_updates": 10}).total_updates == 10  # an option still wins
    profile.write_text("[sam-vgm]\ntotal_updates = 3000\n")
    with pytest.raises(vfm.KitError, match=r"table \[sam-vgm\] is not a method"):
        vfm.load_config(profile, "sam")
    profile.write_text("[sam]\ntotal_updatez = 3000\n")
    with pytest.raises(vfm.KitError, match=r"\[sam\]: unknown field 'total_updatez'"):
        vfm.load_config(profile, "sam")


def _one_state_each(replay: vfm.Replay, cfg: vfm.Config, lengths: list[int]) -> dict[int, int]:
    """Episodes of these lengths into the replay, state k's mask marking action k: {state number: k}."""
    obs, marks, n = np.zeros((cfg.channels, vfm.LOCAL_PX, vfm.LOCAL_PX), np.float32), {}, 0

    def add() -> int:
        nonlocal n
        mask = np.zeros(cfg.n_actions, bool)
        mask[n % cfg.n_actions] = True
        k = replay.add_state(obs, mask)
        marks[k], n = n % cfg.n_actions, n + 1
        return k

    for length in lengths:
        s = add()
        for step in range(length):
            s2 = add()
            replay.add(s, 0, -1.0, 0.1, step == length - 1, s2)
            s = s2
    return marks


def test_replay_keeps_every_held_transitions_states_however_short_the_episodes():
    """Episodes of one command store two states a transition: the ring grows before it would overwrite
    a state a held transition points at, so every held transition stays sampleable, uniformly."""
    cfg = smoke("sam")
    replay = vfm.Replay(40, cfg)
    marks = _one_state_each(replay, cfg, [1] * 200)
    assert replay.n_states >= 2 * 40 and len(replay) == 40
    for slot in range(40):  # every held transition's two states are the ones stored for it
        for number in (replay.s[slot], replay.s2[slot]):
            assert np.flatnonzero(replay.masks(np.array([number]))[0]).tolist() == [marks[number]]
    drawn = np.concatenate([replay.sample(np.random.default_rng(i), 8) for i in range(100)])
    assert set(drawn.tolist()) == set(range(40))
    resumed = vfm.Replay(40, cfg)  # a grown ring goes through a checkpoint whole
    resumed.load_state_dict(replay.state_dict())
    numbers = np.concatenate([replay.s, replay.s2])
    assert resumed.n_states == replay.n_states and np.array_equal(resumed.masks(numbers), replay.masks(numbers))
    stale = {**replay.state_dict(), "states_written": replay.states_written + replay.n_states}
    with pytest.raises(vfm.KitError, match="states it no longer has"):  # a ring that lost them, as before it grew
        vfm.Replay(40, cfg).load_state_dict(stale)
    usual = vfm.Replay(40, cfg)
    _one_state_each(usual, cfg, [5] * 60)  # episodes of 4 or more commands: the ring never grows
    assert usual.n_states == 40 + 40 // 4 + 2


def test_replay_memory_per_transition():
    cpu = vfm.load_config(vfm.CONFIG_DIR / "cpu.toml", "sam-vfm-sig")
    paper = vfm.load_config(None, "sam-vfm-sig")
    per_cpu = vfm.Replay(cpu.replay_size, cpu).nbytes / cpu.replay_size
    per_paper = vfm.Replay(paper.replay_size, paper).nbytes / paper.replay_size
    assert per_cpu < 45e3  # 32 px bf16 (64 px: 43.6 KB): smaller than the compact 128 px codes it replaced (102 KB)
    assert per_paper * paper.replay_size <= 2.1e9  # 128 px fp32, 4 channels, 1.25 states per transition


def test_a_few_updates_on_a_fixed_batch_lower_the_loss():
    torch.manual_seed(0)
    cfg = smoke()
    replay = vfm.fill_replay(cfg, 40, room_seed=2)
    learner = vfm.Learner(cfg, torch.device("cpu"))
    idx = np.arange(len(replay))[:16]
    losses = [learner.update(replay, idx)[0] for _ in range(80)]
    # Huber in its linear regime (rewards of -15 after scaling): a steady, not a sudden, descent
    assert losses[-1] < 0.92 * losses[0]
    assert sum(b < a for a, b in zip(losses, losses[1:])) >= 60


class Crash(Exception):
    pass


def crash_at(n: int):
    """A stop callback that dies like kill -9 once n updates are done: nothing more is saved."""
    def stop(updates: int) -> bool:
        if updates >= n:
            raise Crash
        return False
    return stop


def test_resume_after_a_crash_matches_an_uninterrupted_run(tmp_path):
    cfg = smoke(total_updates=90, checkpoint_every=40, learning_starts=40)
    straight, crashed = tmp_path / "straight", tmp_path / "crashed"
    vfm.train(cfg, straight)

    with pytest.raises(Crash):  # nothing is saved after the checkpoint at 40 updates
        vfm.train(cfg, crashed, stop=crash_at(70))
    saved = torch.load(crashed / "checkpoint.pt", weights_only=True)
    assert saved["updates"] == 40
    result = vfm.train(cfg, crashed)
    assert result["resumed"] and result["updates"] == 90
    a = torch.load(straight / "models" / "u000090.pt", weights_only=True)["model"]
    b = torch.load(crashed / "models" / "u000090.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert train_log_without_clock(straight / "train.jsonl") == train_log_without_clock(crashed / "train.jsonl")


def test_a_crash_before_the_first_checkpoint_starts_clean(tmp_path):
    cfg = smoke(total_updates=30, learning_starts=40, checkpoint_every=1000)
    straight, crashed = tmp_path / "straight", tmp_path / "crashed"
    vfm.train(cfg, straight)

    with pytest.raises(Crash):
        vfm.train(cfg, crashed, stop=crash_at(20))
    assert not (crashed / "checkpoint.pt").exists() and (crashed / "train.jsonl").read_text()
    vfm.train(cfg, crashed)
    assert train_log_without_clock(straight / "train.jsonl") == train_log_without_clock(crashed / "train.jsonl")


def test_interrupt_saves_and_resumes(tmp_path):
    cfg = smoke(total_updates=30, learning_starts=40)
    out = tmp_path / "run"
    r = vfm.train(cfg, out, stop=lambda updates: updates >= 12)
    assert r["status"] == "interrupted" and r["updates"] == 12
    assert torch.load(out / "checkpoint.pt", weights_only=True)["updates"] == 12
    assert vfm.train(cfg, out)["updates"] == 30


def test_a_signal_during_training_saves_a_checkpoint_and_ships_nothing(tmp_path):
    """Ctrl-C or SIGTERM reaching train() itself (a notebook, a stage) ends the loop between two steps
    with a checkpoint; the result names the signal, no model is chosen, and the caller's handler is back."""
    cfg = smoke(total_updates=30, learning_starts=40, log_every=10)
    before = signal.getsignal(signal.SIGTERM)

    def on_log(info: dict) -> None:
        if info["updates"] >= 5:
            os.kill(os.getpid(), signal.SIGTERM)

    r = vfm.train(cfg, tmp_path / "run", on_log=on_log)
    assert r["status"] == "interrupted" and r["signal"] == signal.SIGTERM
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["updates"] == r["updates"] == 10
    assert not (tmp_path / "run" / "model.pt").exists() and signal.getsignal(signal.SIGTERM) is before
    assert vfm.train(cfg, tmp_path / "run")["updates"] == 30  # and it resumes


def test_corrupted_and_mismatched_checkpoints_are_refused(tmp_path):
    cfg = smoke(total_updates=5, learning_starts=40)
    out = tmp_path / "run"
    vfm.train(cfg, out)
    vfm.select_model(cfg, out)
    model = out / "model.pt"
    policy = vfm.policy_for(cfg, model)
    assert isinstance(policy, vfm.QPolicy)
    with pytest.raises(vfm.KitError, match="holds a sam-vfm-sig network"):
        vfm.policy_for(smoke("st-com"), model)
    with pytest.raises(vfm.KitError, match="holds a sam-vfm-sig network"):
        vfm.policy_for(smoke(net_width=16), model)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(model.read_bytes()[:1000])
    with pytest.raises(vfm.KitError, match="not a readable vfm checkpoint"):
        vfm.policy_for(cfg, bad)
    with pytest.raises(vfm.KitError, match="not found"):
        vfm.policy_for(cfg, tmp_path / "none.pt")
    # a pickle that would run code is refused by weights_only loading
    class Evil:
        def __reduce__(self):
            return (shutil.rmtree, (str(tmp_path / "victim"),))
    (tmp_path / "victim").mkdir()
    torch.save({"meta": {"kit": "vfm"}, "model": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(vfm.KitError):
        vfm.policy_for(cfg, tmp_path / "evil.pt")
    assert (tmp_path / "victim").exists()


def test_nonfinite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = smoke(total_updates=60, checkpoint_every=20, learning_starts=40)
    out = tmp_path / "run"
    real = vfm.Learner.update

    def poisoned(self, replay, idx):
        loss, q = real(self, replay, idx)
        return (float("nan"), q) if self.opt.state and len(replay) > 40 + 30 else (loss, q)

    monkeypatch.setattr(vfm.Learner, "update", poisoned)
    with pytest.raises(vfm.KitError, match="non-finite loss"):
        vfm.train(cfg, out)
    assert torch.load(out / "checkpoint.pt", weights_only=True)["updates"] == 20


def test_epsilon_schedule():
    cfg = vfm.load_config(None, "sam-vfm-sig")
    assert vfm.epsilon_at(cfg, 0) == 1.0 and vfm.epsilon_at(cfg, 999) == 1.0
    assert vfm.epsilon_at(cfg, 1000) == 1.0
    assert vfm.epsilon_at(cfg, 2500) == pytest.approx(0.55)
    assert vfm.epsilon_at(cfg, 4000) == pytest.approx(0.1) and vfm.epsilon_at(cfg, 40000) == pytest.approx(0.1)


class ConstantQ(torch.nn.Module):
    """A dead network: the same Q-value for every action of every state."""

    spatial = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0], vfm.LOCAL_PX * vfm.LOCAL_PX)


def test_a_constant_q_map_does_not_always_choose_pixel_0_and_replays_the_same():
    cfg = smoke()
    env = vfm.VfmEnv(cfg)
    policy = vfm.QPolicy(ConstantQ(), cfg, torch.device("cpu"), epsilon=0.0)

    def first_choice(seed: int, episode: int) -> int:
        env.reset(seed=seed, options={"episode": episode})
        return policy(env, np.random.default_rng(np.random.SeedSequence([seed, episode, vfm.POLICY_STREAM])))

    picks = [first_choice(1, e) for e in range(6)]
    assert 0 not in picks and len(set(picks)) > 1  # ties are broken at random, not to pixel 0
    assert all(env.action_mask()[a] for a in picks[-1:])  # and only among valid actions
    assert [first_choice(1, e) for e in range(6)] == picks  # the same (seed, episode), the same pixel
    env.close()


def test_double_dqn_target_breaks_ties_at_random_among_valid_actions():
    torch.manual_seed(0)
    q_online = torch.zeros(200, 4)  # every action tied
    q_target = torch.tensor([[0.0, 1.0, 2.0, 3.0]]).repeat(200, 1)
    valid = torch.tensor([[True, True, True, False]]).repeat(200, 1)
    y = vfm.double_dqn_targets(q_online, q_target, torch.zeros(200), torch.ones(200), valid)
    assert set(y.tolist()) == {0.0, 1.0, 2.0}  # each valid tied action is chosen, never the masked one


def _kill_head(net: vfm.QNet) -> None:
    """Make the head's first ReLU layer never active: the Q-map becomes the last bias everywhere."""
    with torch.no_grad():
        net.head[0].weight.zero_()
        net.head[0].bias.fill_(-1.0)


def test_the_health_check_tells_a_dead_head_from_a_live_one():
    cfg = smoke()
    probes = vfm.health_probes(cfg)
    net = vfm.build_qnet(cfg)
    alive = vfm.network_health(net, cfg, torch.device("cpu"), probes)
    assert alive["healthy"] and alive["q_spread"] > vfm.HEALTH_SPREAD_MIN and alive["plateau"] < 1.0
    _kill_head(net)
    dead = vfm.network_health(net, cfg, torch.device("cpu"), probes)
    assert not dead["healthy"] and dead["q_spread"] == 0.0 and dead["dead_head1"] == 1.0
    assert dead["plateau"] == 1.0  # every valid action ties at the max: the plateau share sees it
    steer = vfm.build_qnet(smoke("st-com"))
    assert vfm.network_health(steer, smoke("st-com"), torch.device("cpu"), vfm.health_probes(smoke("st-com")))["healthy"]


def _dies_after(n: int):
    real = vfm.Learner.update

    def update(self, replay, idx):
        out = real(self, replay, idx)
        if self.opt.state and getattr(self, "_updates", 0) >= n:
            _kill_head(self.net)
        self._updates = getattr(self, "_updates", 0) + 1
        return out
    return update


def test_a_run_whose_network_dies_ships_its_last_healthy_model(tmp_path, monkeypatch):
    cfg = smoke(total_updates=60, checkpoint_every=20, select_every=20, learning_starts=40, log_every=10)
    monkeypatch.setattr(vfm.Learner, "update", _dies_after(30))
    assert vfm.train(cfg, tmp_path / "run")["status"] == "finished" and not (tmp_path / "run" / "model.pt").exists()
    selected = vfm.select_model(cfg, tmp_path / "run")  # train() trains; its caller chooses the model
    rows = [json.loads(l) for l in (tmp_path / "run" / "validation.jsonl").read_text().splitlines()]
    assert [(r["updates"], r["healthy"]) for r in rows] == [(20, True), (40, False), (60, False)]
    assert "grer" in rows[0] and "grer" not in rows[1]  # a dead network is not even validated
    assert selected["updates"] == 20
    shipped = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    assert shipped["updates"] == 20 and shipped["health"]["healthy"]
    health = [json.loads(l) for l in (tmp_path / "run" / "train.jsonl").read_text().splitlines()
              if json.loads(l).get("kind") == "health"]
    assert health[0]["healthy"] and not health[-1]["healthy"]  # train.jsonl watched it die


def test_a_run_that_is_never_healthy_ships_nothing(tmp_path, monkeypatch):
    cfg = smoke(total_updates=40, checkpoint_every=20, select_every=20, learning_starts=40)
    monkeypatch.setattr(vfm.Learner, "update", _dies_after(0))
    vfm.train(cfg, tmp_path / "run")
    with pytest.raises(vfm.KitError, match="no healthy network"):
        vfm.select_model(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "model.pt").exists()
    assert (tmp_path / "run" / "models" / "u000040.pt").exists()  # kept, for a post-mortem


def test_selection_prefers_no_failures_then_lowest_grer():
    rows = [dict(updates=1000, healthy=True, failures=0, grer=0.9),
            dict(updates=2000, healthy=True, failures=1, grer=0.3),
            dict(updates=3000, healthy=True, failures=0, grer=0.6),
            dict(updates=4000, healthy=False)]
    assert vfm.choose_model(rows, "grer-no-failures")["updates"] == 3000
    assert vfm.choose_model(rows, "last")["updates"] == 3000  # the last *healthy* one
    assert vfm.choose_model(rows[1:2], "grer-no-failures")["updates"] == 2000
    assert vfm.choose_model(rows[3:], "grer-no-failures") is None


def test_selection_rejects_a_model_that_loops_in_place_on_the_validation_rooms():
    rows = [dict(updates=1000, healthy=True, failures=0, grer=0.7, stuck_longest=3),
            dict(updates=2000, healthy=True, failures=0, grer=0.4, stuck_longest=vfm.SELECT_MAX_STREAK),
            dict(updates=3000, healthy=True, failures=1, grer=0.2, stuck_longest=2)]
    assert vfm.choose_model(rows, "grer-clean")["updates"] == 1000
    rows.append(dict(updates=1500, healthy=True, failures=0, grer=0.5, stuck_longest=9))
    assert vfm.choose_model(rows, "grer-clean")["updates"] == 1500  # among clean ones a short loop is no matter
    rows.pop()
    assert vfm.choose_model(rows, "grer-no-failures")["updates"] == 2000  # blind to the loop
    # none clean: fewest failures first, then the shorter loop
    assert vfm.choose_model(rows[1:], "grer-clean")["updates"] == 2000
    rows[1]["stuck_longest"] = 50
    rows.append(dict(updates=4000, healthy=True, failures=0, grer=0.9, stuck_longest=25))
    assert vfm.choose_model(rows[1:], "grer-clean")["updates"] == 4000
    assert vfm.Config().select_criterion == "grer-clean"


def test_training_episodes_have_their_own_command_cap(tmp_path):
    cfg = smoke(total_updates=10, learning_starts=40, train_command_budget=7)
    vfm.train(cfg, tmp_path / "run")
    lengths = [json.loads(l)["length"] for l in (tmp_path / "run" / "train.jsonl").read_text().splitlines()
               if "length" in json.loads(l)]
    assert lengths and max(lengths) <= 7 and cfg.command_budget == 40  # evaluation keeps its own


def test_the_test_seed_cannot_choose_models():
    with pytest.raises(vfm.KitError, match="select_seed.*test set"):
        smoke(select_seed=9)


def test_training_seeds_never_train_on_the_validation_or_test_rooms():
    assert vfm.training_seeds(vfm.load_config(None, "sam", {"train_seeds": 3})) == [1000, 1001, 1002]
    for seed, runs in ((9, 1), (1, 1), (7, 3)):  # 7, 8, 9 would include the test seed
        with pytest.raises(vfm.KitError, match="train_seed"):
            vfm.load_config(None, "sam", {"train_seed": seed, "train_seeds": runs})


def test_the_same_weights_save_to_the_same_bytes(tmp_path):
    """A checkpoint's bytes depend on its weights only (not on the temp file's name or the pid), so a
    model made again, here or on a Ray worker, can be compared by its SHA-256."""
    torch.manual_seed(0)
    state = {"net": vfm.build_qnet(vfm.load_config(SMOKE, "sam")).state_dict(), "updates": 3}
    vfm.atomic_torch_save(state, tmp_path / "a.pt")
    vfm.atomic_torch_save(state, tmp_path / "sub" / "b.pt")
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "sub" / "b.pt").read_bytes()
    assert torch.load(tmp_path / "a.pt", weights_only=True)["updates"] == 3


def test_the_plateau_share_counts_ties_with_the_max_beyond_the_argmax_itself():
    """0 where one valid action holds the max, whatever the number of actions (18 headings or a
    pixel map), 1 where every valid action ties; masked actions never count."""
    valid = np.ones((1, 18), bool)
    one_max = np.arange(18, dtype=float)[None]
    assert vfm.plateau_share(one_max, valid)[0] == 0.0  # a healthy steering map: no tie, not 1/18
    two = one_max.copy()
    two[0, 3] = 17.0
    assert vfm.plateau_share(two, valid)[0] == 1 / 17
    assert vfm.plateau_share(np.zeros((1, 18)), valid)[0] == 1.0
    masked = valid.copy()
    masked[0, 3] = False  # the tie is with a masked action: none
    assert vfm.plateau_share(two, masked)[0] == 0.0
    pixels = np.zeros((2, 4096))
    pixels[0, :410] = 5.0  # a tenth of the map at its max
    pixels[1, 7] = 5.0
    assert np.allclose(vfm.plateau_share(pixels, np.ones((2, 4096), bool)), [409 / 4095, 0.0])


def test_a_leaky_head_has_no_plateau_where_every_unit_is_off():
    """The SAM-VFM plateau of the cpu profile: where all 8 units of the head's last hidden layer are
    off, the Q-map is the last bias, one exact value over a tenth of the map and more. With
    head_leak > 0 the units still pass a trace of their input there, and the tie is gone."""
    cfg = smoke()
    probes = vfm.health_probes(cfg)
    for leak, flat in ((0.0, True), (0.01, False)):
        torch.manual_seed(0)
        net = vfm.build_qnet(vfm.Config(**{**vars(cfg), "head_leak": leak}))
        with torch.no_grad():
            net.head[1].bias.fill_(-100.0)  # every unit of the last hidden layer off, on every input
        h = vfm.network_health(net, cfg, torch.device("cpu"), probes)
        assert (h["plateau"] == 1.0) == flat and (h["plateau"] < 0.01) != flat


def test_a_model_with_another_head_is_refused(tmp_path):
    cfg = smoke()
    leaky = vfm.Config(**{**vars(cfg), "head_leak": 0.01})
    path = tmp_path / "m.pt"
    vfm.atomic_torch_save({"meta": vfm.net_meta(leaky), "model": vfm.build_qnet(leaky).state_dict()}, path)
    assert vfm.load_qnet(path, leaky, torch.device("cpu")).head_leak == 0.01
    with pytest.raises(vfm.KitError, match="head_leak=0.01"):
        vfm.load_qnet(path, cfg, torch.device("cpu"))
