#!/usr/bin/env python3
"""VFM exploration kit: spatial action maps + visit frequency maps, in one file.

Reproduces "Spatial Action Maps Augmented with Visit Frequency Maps for Exploration Tasks": a robot
in a PyBullet room explores until it sees a target cube. The file has two halves.

The paper's system, in data-flow order (a reader who wants the algorithm stops at the divider):
  config                        Config (defaults: the paper), the named shifted worlds, TOML profiles (a
                                `base` line names the profile they change) and --set loading, validation;
                                code from files (your agent, your penalty: run only when the command line asks)
  files and run layouts         atomic writes, whole-line appends, one process per run folder; the run
                                layout (TrainingRun, EvalRun, Artifacts: every path of a run)
  world                         seeded rooms (and worlds of your own: plan files, the seeded house); the
                                PyBullet scene, contacts and sensor rays
  sensing and maps              scans -> overhead map, configuration space, VFM; the planner (specified as
                                scikit-image's MCP_Geometric); local state
  actions, rewards and metrics  spatial goals, idle commands, revisit penalties (and yours), GRER / CE / PE,
                                stuck and barren runs, the record schema
  environment                   VfmEnv (gymnasium, registered as vfm/Explore-v0): one command per step
  policies                      RAND, epsilon-greedy over a Q-network, FRONTIER; plug-in agents (eval --agent)
  network                       the input encoding, the ResNet-18 Q-network and its checkpoints
  replay and training           replay of encoded states, double DQN, health checks, the training
                                loop, selection
  evaluation and tables         seeded evaluation, records, paired comparisons (compare), the paper's
                                claims, Tables 4.1-4.4 and Figure 4.1
  rendering                     GIFs of episodes, training curves
  CLI                           train, eval (and plug-in agents), render, tables, compare, curves, schema; main()
  compiled kernels              the planner and ndimage's dilation compiled with numba, bit for bit (its
                                costs by Dial's buckets, its paths by its own heap, searched only as far
                                as asked): skip on a first read

THE MACHINERY, after the divider (it runs the system at scale and names the half above, never the
reverse; tests/test_layout.py checks that):
  reproduce                     paper-tables and reproduce: stages, the final gate, the ledger
                                (report.json, the machines that ran it) and the executors (this process,
                                child processes side by side, Ray tasks)
  ablate                        a variant's runs trained, chosen and gated as shipped, compared against a base
  shifted worlds                the shifts command, its tables and figure
  scale study                   the scale command, its tables and figure
  benchmark                     env step, update and training-step timings (one run alone and runs side
                                by side), FLOPs per update; the bench command

`python vfm.py --help` lists the commands.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import functools
import hashlib
import importlib.metadata
import importlib.util
import io
import json
import math
import multiprocessing
import operator
import os
import platform
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import gymnasium as gym
import torch
import torch.nn.functional as F
from torch import nn
from scipy import ndimage
import numba


class KitError(Exception):
    """A user-facing error: the CLI prints its message as one line and exits non-zero."""


# =====================================================================================
# config
# =====================================================================================
# In: the method's name, a TOML profile (configs/*.toml), --set overrides. Out: one validated, frozen Config (the other
# sections' only settings) and its resolved TOML. Skip on a first read: *_RULES and the profile loader.

# The map geometry every section shares (the config's limits and the action space depend on it).
PIXELS_PER_M = 128  # all maps: 1 px = 7.8 mm
LOCAL_PX = 128  # local state and action maps are 128 x 128 px ...
LOCAL_HALF_M = LOCAL_PX / PIXELS_PER_M / 2  # ... covering 1.0 x 1.0 m around the robot

KIT_DIR = Path(__file__).resolve().parent  # on PYTHONPATH of every Ray worker: the kit at the same path on each node
CONFIG_DIR = KIT_DIR / "configs"  # the profiles: paper.toml, cpu.toml, ...

METHODS = ("sam-vfm-sig", "sam-vfm", "sam", "st-com", "rand", "frontier")
# The revisit penalties by name (--set penalty=NAME): each a formula of the re-seen pixels' visit counts, the
# room's size and the new pixels, written beside the reward (revisit_penalty); a new one is one entry there.
PENALTIES: dict[str, Callable[[np.ndarray, int, int], float]] = {}
ACTIONS = ("spatial", "steering")
POLICIES = ("learned", "random", "frontier", "agent")  # agent: a plug-in's, set by eval --agent
PRECISIONS = ("fp32", "bf16")
# Shifted worlds (design: artifacts/README.md): named world changes over a profile, to evaluate models one step outside
# their training rooms; shift_values() scales the command budget with room area, so "failed" keeps its meaning.
SHIFTS: dict[str, dict[str, Any]] = {
    "room-4.5m": {"room_size_m": 4.5, "obstacles_min": 1, "obstacles_max": 45},  # obstacles scale with area
    "room-6m": {"room_size_m": 6.0, "obstacles_min": 1, "obstacles_max": 80},
    "dense": {"obstacles_min": 21, "obstacles_max": 40},  # the 3 m room, spacing rule unchanged
    "short-sensor": {"sensor_range_m": 0.15},
    "house": {"layout": "house", "room_size_m": 6.0, "idle_spot_memory": True},  # 3-6 rooms behind doorways
    # (house_room), the 6 m budget
}
NO_SHIFT = "none"
CHOICES = {"method": METHODS, "penalty": PENALTIES.keys(), "action": ACTIONS, "policy": POLICIES,
           "precision": PRECISIONS, "device": ("auto", "cpu", "cuda"),
           "select_criterion": ("grer-clean", "grer-no-failures", "last"), "discount_by": ("command", "distance"),
           "shift": (NO_SHIFT, *SHIFTS)}  # str fields
CODE_FIELDS = ("penalty",)  # str fields that may name code of yours instead of a choice ("Code from files")
WRITTEN_WHEN_SET = ("penalty_sha256", "layout", "layout_sha256", "idle_spot_memory")  # config.toml holds these
# only when set (older files stay as they were)
TEST_SEED = 9  # the paper's evaluation rooms: the test set, never used to choose anything
LABEL_CHARS = re.compile(r"[a-z0-9._-]{1,40}")  # a label names files and table rows

# Each method is a preset over the same config fields; a config file may override any of them
# (that is how an ablation is written: a config, not a code branch).
METHOD_PRESETS: dict[str, dict[str, Any]] = {
    "sam-vfm-sig": dict(use_vfm=True, action="spatial", penalty="sigmoid", policy="learned"),
    "sam-vfm": dict(use_vfm=True, action="spatial", penalty="incremental-sum", policy="learned"),
    "sam": dict(use_vfm=False, action="spatial", penalty="none", policy="learned"),
    "st-com": dict(use_vfm=True, action="steering", penalty="incremental-sum", policy="learned"),
    "rand": dict(use_vfm=True, action="spatial", penalty="sigmoid", policy="random"),
    "frontier": dict(use_vfm=True, action="spatial", penalty="sigmoid", policy="frontier"),
}
LEARNED_METHODS = tuple(m for m in METHODS if METHOD_PRESETS[m]["policy"] == "learned")


@dataclass(frozen=True)
class Config:
    """Every knob of the kit; defaults are the paper's, and where the paper is vague the authors' code
    (README, "Deviations", says where and why we differ from either)."""

    method: str = "sam-vfm-sig"  # name of the method preset these settings came from
    label: str = "sam-vfm-sig"  # the name records and tables use: the method's, unless an ablation sets its own
    # --- world ---
    room_size_m: float = 3.0  # side of the square room's interior
    obstacles_min: int = 1  # fewest obstacle cubes per room
    obstacles_max: int = 20  # most obstacle cubes per room
    obstacle_size_m: float = 0.1  # side of an obstacle cube
    obstacle_gap_m: float = 0.16  # least free gap between two obstacles and between obstacle and wall
    target_size_m: float = 0.044  # side of the target cube
    min_target_distance_m: float = 0.5  # target spawns at least this far from the robot (never seen at reset)
    layout: str = ""  # a world of another shape: "" the square room above; "house" the seeded house (shift house);
    # path/to/plan.toml a plan of yours (README, "Other worlds: shifted, and your own"), which rules over room_size_m
    # and the obstacles
    layout_sha256: str = ""  # the plan file's SHA-256 (the kit writes it; config.toml holds both only when set)
    # --- sensing ---
    sensor_range_m: float = 0.25  # depth sensor range
    sensor_fov_deg: float = 90.0  # depth sensor horizontal field of view
    sensor_rays: int = 91  # rays per scan (1 deg apart at the defaults: 4.4 mm at full range)
    scan_every_m: float = 0.05  # a scan at least every this much travel (and at every action's end)
    scan_every_deg: float = 45.0  # a scan at least every this much turning on the spot
    # --- state, actions and rewards ---
    use_vfm: bool = True  # include the visit frequency map channel (4 channels; 3 without)
    action: str = "spatial"  # "spatial" (128x128 pixel map) or "steering" (fixed headings)
    steering_directions: int = 18  # number of steering headings, evenly spaced, straight ahead first
    steering_step_m: float = 0.25  # length of one steering command
    penalty: str = "sigmoid"  # revisit penalty: one of PENALTIES, or your function, FILE.py:NAME (revisit_penalty)
    penalty_sha256: str = ""  # the SHA-256 of that file (the kit writes it; config.toml holds it only when set)
    collision_penalty: float = 15000.0  # reward for a collision or no movement (replaces the step's)
    idle_is_no_movement: bool = False  # a command that goes nowhere and sees almost nothing new (a turn in a
    # corner) also gets collision_penalty, as the stuck metric counts it (the paper: only no movement does)
    mask_idle: bool = True  # no action the plan says is idle (ends < 1 cm away, can reveal < 10 new px): README
    # Deviations 23 (the paper masks nothing of the kind); false: the paper's valid actions only
    idle_spot_memory: bool = False  # with mask_idle (no effect without): a never-seen pixel a scan from this very
    # spot had in reach and did not mark is not counted again there (Deviations 23; on in the house: its thin walls)
    command_budget: int = 500  # commands before an evaluation episode is truncated and counted as failed
    shift: str = "none"  # a shifted world (SHIFTS) laid over the rest of the config; "none": the profile's own
    train_command_budget: int = 500  # commands before a training episode is cut (bootstrapped, not terminal)
    # --- policy ---
    policy: str = "learned"  # learned (Q-network), random (uniform over valid actions), frontier, agent (a plug-in)
    eval_epsilon: float = 0.01  # epsilon-greedy exploration of a learned policy in evaluation
    # --- network ---
    net_width: int = 64  # channels of the first ResNet-18 stage (64 = the paper; stages are 1x,2x,4x,8x)
    net_input_px: int = 128  # the 128 px state is resized to this for the network (128 = the paper)
    head_leak: float = 0.0  # negative slope of the spatial head's hidden ReLUs (0 = the paper's ReLU); > 0 keeps a
    # region where every unit of a narrow head is off from being one exact value, the head's bias (Deviations 24)
    precision: str = "fp32"  # "fp32" or "bf16" (autocast; master weights stay fp32)
    device: str = "auto"  # "cpu", "cuda" or "auto" (cuda when available)
    train_threads: int = 1  # torch threads of a training run: its bytes depend on it, so it is config, not the
    # machine's core count (1: two 1-thread runs side by side learn 1.25-2.2x faster than one 2-thread run)
    # --- training (double DQN) ---
    train_seed: int = 1000  # training seed: network init, replay sampling, exploration and training rooms
    train_seeds: int = 1  # training runs per learned method in `reproduce`: seeds train_seed, train_seed + 1, ...
    total_updates: int = 35000  # gradient updates, one per environment step after learning_starts
    learning_starts: int = 1000  # random-policy transitions before the first update
    replay_size: int = 6000  # transitions kept in the replay buffer
    batch_size: int = 32  # transitions per update
    lr: float = 0.01  # SGD learning rate
    momentum: float = 0.9  # SGD momentum
    weight_decay: float = 1e-4  # SGD weight decay
    grad_clip: float = 10.0  # gradient-norm clip
    gamma: float = 0.99  # discount per command (the paper's equations) ...
    discount_by: str = "command"  # ... or "distance": gamma ** (metres / gamma_distance_m), the authors' code
    gamma_distance_m: float = 0.25  # metres per factor gamma when discount_by = "distance"
    target_update: int = 1000  # environment steps between target-network copies
    eps_start: float = 1.0  # epsilon when learning starts ...
    eps_end: float = 0.1  # ... decays linearly to this ...
    eps_steps: int = 3000  # ... over this many steps
    reward_scale: float = 1.0  # rewards are multiplied by this before learning (1 = the paper)
    checkpoint_every: int = 1000  # updates between checkpoints (one is also written at the end)
    log_every: int = 100  # environment steps between progress lines and TensorBoard scalars
    qmap_every: int = 1000  # environment steps between Q-map images in TensorBoard
    # --- health and model selection (not in the paper, which ships its last network) ---
    select_every: int = 7000  # the saved models at multiples of this many updates are validated, and the last
    select_seed: int = 1  # room seed of the validation episodes (seed 1: the validation set)
    select_episodes: int = 20  # validation rooms per validated model: rooms 0..select_episodes-1 of select_seed
    gate_episodes: int = 100  # reproduce's final gate: rooms of select_seed after the validation's, which every shipped
    # model plays before any seed-9 evaluation (0 failures, GATE_MAX_STREAK, GATE_PLATEAU_MAX, or the run stops); 0: off
    select_criterion: str = "grer-clean"  # among healthy validated models: lowest GRER of the clean ones (no
    # failure, longest stuck run < SELECT_MAX_STREAK; else fewest failures, then the shorter such run, then GRER;
    # ties go to the later model); "grer-no-failures": the same without the streak; "last": the last healthy

    def with_method(self, method: str) -> "Config":
        """This config with a method preset applied (the preset's fields only)."""
        if method not in METHOD_PRESETS:
            raise KitError(f"unknown method '{method}' (choose from: {', '.join(METHODS)})")
        return dataclasses.replace(self, method=method, label=method, **METHOD_PRESETS[method])

    @property
    def channels(self) -> int:
        """Number of state channels."""
        return 4 if self.use_vfm else 3

    @property
    def n_actions(self) -> int:
        """Size of the discrete action space."""
        return LOCAL_PX * LOCAL_PX if self.action == "spatial" else self.steering_directions


# The roles a field plays in the checks of provenance and of a checkpoint's fit: "name" says what records and tables
# call a run (config_changes leaves it out); "run" tells apart the runs of one profile (a model plays under its own);
# "network" shapes the Q-network a checkpoint holds (META_NETWORK: what must match); "pipeline" says only which runs
# are made, where and how they are checked (never what a run learns or plays, but for the float bytes that the thread
# count and the device give). Every other field is what a run learns and plays: its world, its method, its training.
FIELD_ROLES: dict[str, tuple[str, ...]] = {
    "name": ("method", "label"), "run": ("train_seed",),
    "network": ("use_vfm", "action", "net_width", "net_input_px", "head_leak"),
    "pipeline": ("shift", "device", "train_threads", "train_seeds", "gate_episodes")}


def fields_of(*roles: str) -> tuple[str, ...]:
    """The config fields of these roles (FIELD_ROLES)."""
    return tuple(k for r in roles for k in FIELD_ROLES[r])


def _finite_number(v: Any) -> bool:
    """A real number (not a bool), finite."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# What each field's value must be: (fields, test of one value, what the error says). Checked in order.
FIELD_RULES: list[tuple[tuple[str, ...], Callable[[Any], bool], str]] = [
    (("room_size_m", "obstacle_size_m", "target_size_m", "sensor_range_m", "scan_every_m",
      "scan_every_deg", "steering_step_m", "lr", "gamma_distance_m", "reward_scale"),
     lambda v: _finite_number(v) and v > 0, "must be a positive number"),
    (("obstacle_gap_m", "min_target_distance_m", "collision_penalty", "momentum", "weight_decay",
      "grad_clip"), lambda v: _finite_number(v) and v >= 0, "must be a finite number >= 0"),
    (("head_leak",), lambda v: _finite_number(v) and 0 <= v < 1, "must lie in [0, 1)"),
    (("gamma", "eps_start", "eps_end", "eval_epsilon"), lambda v: 0.0 <= v <= 1.0, "must lie in [0, 1]"),
    (("net_width", "total_updates", "replay_size", "batch_size", "target_update", "eps_steps", "checkpoint_every",
      "log_every", "qmap_every", "select_every", "select_episodes", "train_command_budget", "command_budget",
      "steering_directions", "train_seeds", "train_threads"), lambda v: v >= 1, "must be >= 1"),
    (("obstacles_min", "train_seed", "select_seed", "gate_episodes"), lambda v: v >= 0, "must be >= 0"),
    (("sensor_rays",), lambda v: v >= 2, "must be >= 2"),
    (("net_input_px",), lambda v: v in (16, 32, 64, 128),
     "must be one of 16, 32, 64, 128 (128 divided by a power of two)"),
    (("room_size_m",), lambda v: 1.0 <= v <= 20.0, "must lie in [1, 20] m"),
    (("sensor_fov_deg",), lambda v: 0 < v <= 180, "must lie in (0, 180]"),
    (("sensor_range_m", "steering_step_m"), lambda v: v <= LOCAL_HALF_M,
     f"must be <= {LOCAL_HALF_M} m (half the local map)"),
    (("label",), lambda v: bool(LABEL_CHARS.fullmatch(v)), "must be 1-40 of a-z, 0-9, '.', '_', '-'"),
]
# Rules between fields: (field, test of the config, what the error says).
CROSS_RULES: list[tuple[str, Callable[[Any], bool], Callable[[Any], str]]] = [
    ("select_seed", lambda c: c.select_seed != TEST_SEED,
     lambda c: f"seed {TEST_SEED} is the test set; choose models on another seed (1)"),
    ("train_seed", lambda c: not {c.select_seed, TEST_SEED} & set(training_seeds(c)),
     lambda c: f"its runs {training_seeds(c)} would train on the rooms of the validation seed "
               f"({c.select_seed}) or of the test seed ({TEST_SEED}); choose seeds away from both (1000)"),
    ("learning_starts", lambda c: c.learning_starts >= c.batch_size,
     lambda c: f"must be >= batch_size ({c.batch_size})"),
    ("replay_size", lambda c: c.replay_size >= c.batch_size, lambda c: f"must be >= batch_size ({c.batch_size})"),
    ("obstacles_max", lambda c: c.obstacles_max >= c.obstacles_min,
     lambda c: f"must be >= obstacles_min ({c.obstacles_min})"),
    ("select_every", lambda c: c.select_every % c.checkpoint_every == 0 or c.select_every >= c.total_updates,
     lambda c: f"must be a multiple of checkpoint_every ({c.checkpoint_every}): only checkpoints are saved models"),
    # (else selection skips the models it is due to validate, unsaid; past total_updates only the last is due)
    ("layout", lambda c: c.layout in ("", HOUSE) or c.layout.endswith(".toml"),
     lambda c: f"must be '{HOUSE}' or path/to/plan.toml"),
    ("layout", lambda c: c.layout != HOUSE or c.room_size_m == HOUSE_SIZE_M,
     lambda c: f"the house is a {HOUSE_SIZE_M:g} x {HOUSE_SIZE_M:g} m plan (shift = house sets it and its budget)"),
    ("shift", lambda c: c.shift == NO_SHIFT or not c.layout.endswith(".toml"),
     lambda c: "a plan file is its own world: no shift applies to it (its size and boxes are the plan's)"),
    ("label", lambda c: c.label == c.method or c.label not in METHODS,
     lambda c: f"names another method; an ablation of {c.method} needs a label of its own"),
]


def training_seeds(cfg: Config) -> list[int]:
    """The training seeds of a learned method's runs: train_seed and the train_seeds - 1 after it."""
    return list(range(cfg.train_seed, cfg.train_seed + cfg.train_seeds))


def validate_config(cfg: Config) -> Config:
    """Raise KitError naming the first field whose value makes no sense (FIELD_RULES, CHOICES, CROSS_RULES)."""
    choices = ((n, f"choose from {', '.join(a)}" + (", or FILE.py:NAME (yours)" if n in CODE_FIELDS else ""))
               for n, a in CHOICES.items() if getattr(cfg, n) not in a
               and not (n in CODE_FIELDS and is_code_spec(getattr(cfg, n))))
    fields = ((n, why) for names, test, why in FIELD_RULES for n in names if not test(getattr(cfg, n)))
    cross = ((n, why_of(cfg)) for n, test, why_of in CROSS_RULES if not test(cfg))
    for name, why in (f for fs in (choices, fields, cross) for f in fs):  # (lazy: the first failure raises)
        raise KitError(f"config field '{name}' = {getattr(cfg, name)!r}: {why}")
    return cfg


def load_config(path: Path | None, method: str, overrides: dict[str, Any] | None = None,
                run_config: bool = False, allow_code: bool = False) -> Config:
    """Defaults <- method preset <- TOML file (its base profile first, its [METHOD] table last) <- explicit overrides,
    validated. run_config: the file is a resolved config.toml saved beside a run, whose method must be `method`.
    Code the file names (a penalty FILE.py:NAME) is refused unless allow_code; the overrides' code is the caller's."""
    cfg = Config().with_method(method)
    data = {} if path is None else _profile_data(path, method if run_config else None)
    values = {key: value for key, value in data.items() if not isinstance(value, dict)} | data.get(method, {})
    explicit = {k: _field_value(k, v, "override") for k, v in (overrides or {}).items() if v is not None}
    if digest := next((f"{k}_sha256" for k in FILE_FIELDS if f"{k}_sha256" in explicit), None):
        raise KitError(f"override: {digest} is the kit's record of a file, not a setting")
    base = dataclasses.replace(cfg, **values)
    shifted = shift_values(str(explicit.get("shift", base.shift)), base)
    cfg = validate_config(dataclasses.replace(base, **{**shifted, **explicit}))
    return with_files(cfg, values, "penalty" in explicit or allow_code, path)


BASE_KEY = "base"  # a profile's line naming the profile it changes (a path relative to the file)
_FIELD_TYPES = {f.name: f.type for f in dataclasses.fields(Config)}


def profile_base(path: Path) -> Path | None:
    """The profile a config file's base line names, resolved (None without one)."""
    base = tomllib.loads(path.read_bytes().decode()).get(BASE_KEY)
    return (path.parent / base).resolve() if isinstance(base, str) else None


def _profile_data(path: Path, run_method: str | None = None, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A config file's fields, type-checked, over those of the profile its `base` line names (recursively), its
    [METHOD] tables merged the same way. run_method: a resolved run config, whose method line must be that."""
    try:
        data = tomllib.loads(path.read_bytes().decode())
    except FileNotFoundError:
        raise KitError(f"config file not found: {path}" + (f" (the base of {chain[-1]})" if chain else "")) from None
    except tomllib.TOMLDecodeError as exc:
        raise KitError(f"config file {path} is not valid TOML: {exc}") from None
    if run_method is not None and (saved := data.pop("method", run_method)) != run_method:
        raise KitError(f"{path} is the config of a {saved} run, not of {run_method}")
    merged: dict[str, Any] = {}
    if (base := data.pop(BASE_KEY, None)) is not None:  # (TOML has no null)
        if not isinstance(base, str):
            raise KitError(f"config file {path}: {BASE_KEY} must be a path to a profile, got {base!r}")
        if path.resolve() in chain:
            raise KitError(f"config file {path}: its base profiles name each other in a circle")
        merged = _profile_data(path.parent / base, None, chain + (path.resolve(),))
    for key, value in data.items():
        if not isinstance(value, dict):
            merged[key] = _field_value(key, value, f"config file {path}")
            continue
        if key not in METHODS:  # [METHOD] tables: fields that apply to that method only
            raise KitError(f"config file {path}: table [{key}] is not a method ({', '.join(METHODS)})")
        merged[key] = {**merged.get(key, {}), **{k: _field_value(k, v, f"config file {path} [{key}]")
                                                 for k, v in value.items()}}
    return merged


def shift_values(name: str, base: Config) -> dict[str, Any]:
    """The fields a shifted world sets over `base` (none for "none"): SHIFTS[name], and the command
    budget scaled by the room's area (500 commands in 9 m^2 -> 2000 in 36 m^2)."""
    if name == NO_SHIFT:
        return {}
    if name not in SHIFTS:
        raise KitError(f"unknown shift '{name}' (choose from: {', '.join(SHIFTS)})")
    area = (SHIFTS[name].get("room_size_m", base.room_size_m) / base.room_size_m) ** 2
    return {"shift": name, **SHIFTS[name], "command_budget": round(base.command_budget * area)}


def _field_value(key: str, value: Any, where: str) -> Any:
    """A value for a named config field from a file, an option or --set, type-checked against the field's type
    (ints are accepted for floats); `where` (the file or option) leads each error."""
    if key not in _FIELD_TYPES:
        raise KitError(f"{where}: unknown field '{key}'")
    if key == "method":
        raise KitError(f"{where}: 'method' is chosen with --method, not in a config")
    type_name = _FIELD_TYPES[key]
    kinds = {"float": (int, float), "int": int, "bool": bool, "str": str}[type_name]
    if not isinstance(value, kinds) or (isinstance(value, bool) and type_name != "bool"):  # (a bool is an int)
        raise KitError(f"{where}: config field '{key}' = {value!r}: expected {type_name}")
    return float(value) if type_name == "float" else value


def parse_sets(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` as overrides (a one-field ablation, no file): VALUE as TOML (3, 0.5, true, "text") or text."""
    values: dict[str, Any] = {}
    for item in items:
        key, eq, text = (part.strip() for part in item.partition("="))
        if not eq or not key:
            raise KitError(f"--set '{item}': expected KEY=VALUE, e.g. --set penalty=none")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        values[key] = _field_value(key, value, f"--set {key}")
    return values


def config_to_toml(cfg: Config) -> str:
    """The resolved config as TOML (what is saved beside every run)."""
    values = [(k, v) for k, v in dataclasses.asdict(cfg).items()  # (JSON's true, false and quoted strings: TOML's)
              if k not in WRITTEN_WHEN_SET or v != getattr(Config, k)]
    lines = [f"{k} = {json.dumps(v) if isinstance(v, (bool, str)) else repr(v)}" for k, v in values]
    return "\n".join(["# resolved config written by vfm.py; every field, defaults included", *lines]) + "\n"


def config_from_toml(text: str, where: str) -> Config:
    """A resolved config back from config_to_toml's text (what a stage carries), validated."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise KitError(f"{where} is not valid TOML: {exc}") from None
    method = str(data.pop("method", ""))
    fields = {key: _field_value(key, value, where) for key, value in data.items()}
    return validate_config(dataclasses.replace(Config().with_method(method), **fields))


# --- Code from files (not the paper: your agent, eval --agent SPEC, and your penalty, --set penalty=SPEC) ---
# A SPEC is package.module:name or path/to/file.py:name. Its code runs when the command line names it, or with
# ALLOW_CODE_FLAG: a config file or a run folder that names code (a downloaded model's config.toml, say) is refused,
# as a checkpoint loads its weights only. The file's SHA-256 is written beside every run that ran it (config.toml's
# penalty_sha256, source.json); a run resumed or replayed with a changed file is refused, naming the file.
ALLOW_CODE_FLAG = "--allow-code"


class PluginError(Exception):
    """An exception inside your code (an agent, a penalty): one line, its message and the file and line it came from;
    exit 1."""


def is_code_spec(value: str) -> bool:
    """Whether a config value names code (MODULE:NAME or FILE.py:NAME) rather than a built-in."""
    where, colon, name = value.rpartition(":")
    return bool(colon and where and name)


def code_file(spec: str, what: str) -> tuple[Path, str | None, str]:
    """A SPEC's file, module (None: the file is loaded) and name, nothing run; KitError naming `what` if none."""
    where, _, name = spec.rpartition(":")
    if not where or not name:
        raise KitError(f"{what} {spec!r}: expected package.module:name or path/to/file.py:name")
    if where.endswith(".py"):
        if not Path(where).is_file():
            raise KitError(f"{what} {spec}: no file {where}")
        return Path(where).resolve(), None, name
    if os.getcwd() not in sys.path:  # (a module beside the user, as `python -m` would find it; last in the order)
        sys.path.append(os.getcwd())
    try:
        found = importlib.util.find_spec(where)
    except (ImportError, ValueError) as exc:
        raise KitError(f"{what} {spec}: cannot import {where} ({exc})") from None
    if found is None or found.origin is None:
        raise KitError(f"{what} {spec}: no module {where}")
    return Path(found.origin), where, name


def code_digest(spec: str, what: str) -> str:
    """The SHA-256 of the file a SPEC names (read, not run)."""
    return file_digest(code_file(spec, what)[0])


def load_code(spec: str, what: str) -> Callable[..., Any]:
    """Import a SPEC's callable (its code runs: call this only for code the user asked for)."""
    path, module_name, name = code_file(spec, what)
    if module_name is None and str(path.parent) not in sys.path:  # (so the file may import its neighbours)
        sys.path.append(str(path.parent))
    try:
        loader = None if module_name else importlib.util.spec_from_file_location(f"vfm_code_{path.stem}", path)
        module = importlib.import_module(module_name) if module_name else importlib.util.module_from_spec(loader)
        if loader is not None:
            loader.loader.exec_module(module)
    except Exception as exc:  # its own import failed: its error, where it came from
        raise plugin_error(f"{what.lstrip('-')} {spec}", exc) from None
    if not callable(found := getattr(module, name, None)):
        raise KitError(f"{what} {spec}: {path} defines no callable {name!r}")
    return found


def plugin_error(who: str, exc: BaseException) -> PluginError:
    """Your code's exception as one line: its type and message, and the frame of yours it came from."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename).resolve() != Path(__file__)]
    at = f" ({frames[-1].filename}:{frames[-1].lineno})" if frames else ""
    return PluginError(f"{who}: {type(exc).__name__}: {exc}{at}")


def check_digest(file: Path, recorded: str | None, now: str, where: Path) -> None:
    """KitError when a file (your code, your plan) that `where` recorded differs from the one there now."""
    if recorded and recorded != now:
        raise KitError(f"{file} changed since {where} recorded it (SHA-256 {recorded[:12]}... then, {now[:12]}... "
                       "now); restore it, or start a new run in another folder")


FILE_FIELDS = ("penalty", "layout")  # fields that may name a file (your code, your plan), hashed into KEY_sha256


def field_file(cfg: Config, key: str) -> Path | None:
    """The file a FILE_FIELDS field names (a penalty FILE.py:NAME or module:NAME, a plan.toml), or None: a built-in."""
    value = getattr(cfg, key)
    if key == "penalty":
        return code_file(value, "penalty")[0] if is_code_spec(value) else None
    return Path(value).resolve() if value.endswith(".toml") else None


def with_files(cfg: Config, values: dict[str, Any], run_code: bool, where: Path | None) -> Config:
    """cfg with the SHA-256 of each file its fields name, checked against the one `values` (a run's config.toml)
    recorded for it; code refused unless run_code (named on the command line, or ALLOW_CODE_FLAG); each file used
    once now, so a bad one is one line before anything is written."""
    for key in FILE_FIELDS:
        if (file := field_file(cfg, key)) is None:
            cfg = dataclasses.replace(cfg, **{f"{key}_sha256": ""})
            continue
        if key == "penalty" and not run_code:
            raise KitError(f"{where}: penalty = {cfg.penalty!r} names code ({file}); code named in a config file or a "
                           f"run folder runs only with {ALLOW_CODE_FLAG} (or name it yourself: --set penalty=...)")
        if not file.is_file():
            raise KitError(f"{key} {getattr(cfg, key)}: no such file")
        now = file_digest(file)
        check_digest(file, values.get(f"{key}_sha256") if values.get(key) == getattr(cfg, key) else None, now, where)
        if key == "penalty":
            penalty_function(cfg.penalty)  # (imported now: a missing function is said before anything is written)
        else:
            layout_room(cfg, np.random.default_rng(0))  # (a plan whose robot reaches no target space, said now)
        cfg = dataclasses.replace(cfg, **{f"{key}_sha256": now})
    return cfg


def recorded_files(cfg: Config) -> list[tuple[str, Path]]:
    """The fields whose file's SHA-256 the config records, with the file."""
    return [(k, field_file(cfg, k)) for k in FILE_FIELDS if getattr(cfg, f"{k}_sha256")]


# =====================================================================================
# files and run layouts
# =====================================================================================
# In: a path and what to write. Out: files whole or absent (atomic writes, fsynced whole-line appends), one process per
# run folder (an OS lock), training, evaluation and artifacts paths in one place. Skip on a first read: all of it.

def _naming(exc: OSError, path: Path) -> OSError:
    """The OSError with the path being written, when it names none (a writer's "no space left")."""
    return exc if exc.filename is not None else OSError(exc.errno, exc.strerror, str(path))


def make_dir(out: Path) -> None:
    """mkdir -p, an OS refusal as one KitError line."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise KitError(f"cannot create {out}: {exc.strerror}") from None


@contextlib.contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temp path beside `path` to write; on success it is fsynced and renamed onto `path`, on
    failure removed, so a crash never leaves half a file (the suffix is kept for format guessing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise _naming(exc, path) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file atomically."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def append_line(fh: Any, path: Path, text: str) -> None:
    """Append one line to a log opened with open(path, "ab", buffering=0) and fsync it; a failed
    write (disk full, a signal) is cut back off, so the file never ends in a torn line."""
    fd = fh.fileno()
    size, whole = os.lseek(fd, 0, os.SEEK_END), False
    try:
        data = memoryview((text + "\n").encode())
        while data:  # a full disk may take part of a write before it refuses the rest
            data = data[os.write(fd, data):]
        whole = True
        os.fsync(fd)
    except BaseException as exc:  # disk full, or a signal between two writes or during the fsync
        if not whole or isinstance(exc, OSError):  # a torn line, or one the disk would not keep
            with contextlib.suppress(OSError):
                os.ftruncate(fd, size)
        if isinstance(exc, OSError):
            raise _naming(exc, path) from None
        raise


def copy_atomic(src: Path, dst: Path) -> None:
    """Copy a file atomically."""
    with atomic_output(dst) as tmp:
        shutil.copyfile(src, tmp)


@contextlib.contextmanager
def hold_run_dir(out: Path) -> Iterator[None]:
    """Hold a run folder for this process: flock on OUT/.lock, which the OS releases when the holder dies (a
    crash leaves no stale lock). Another holder: KitError naming its pid. A folder is held once at a time, by
    the function that writes it (train, then select_model; evaluate; a command writing tables)."""
    make_dir(out)
    try:
        fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise KitError(f"cannot create {out / '.lock'}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise KitError(f"{out} is in use by process {holder} (one run per folder); "
                       "wait for it to end or choose another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    try:
        yield
    finally:
        os.close(fd)  # releases the lock


class RunFolder:
    """A folder that one run writes (a training or an evaluation), its resolved config beside the rest."""

    def __init__(self, root: Path):
        self.root, self.config = root, root / "config.toml"

    def claim(self, cfg: Config) -> None:
        """Create it, or accept one made with this config (the caller writes config.toml once the rest checks out)."""
        make_dir(self.root)
        if self.config.exists() and (held := self.config.read_text()) != config_to_toml(cfg):
            with contextlib.suppress(tomllib.TOMLDecodeError):  # (a damaged file: the line below says it differs)
                was = tomllib.loads(held)
                for key, file in recorded_files(cfg):
                    if was.get(key) == getattr(cfg, key):
                        check_digest(file, was.get(f"{key}_sha256"), getattr(cfg, f"{key}_sha256"), self.config)
            raise KitError(f"{self.root} holds a run with a different config ({self.config}); use another --out")


class TrainingRun(RunFolder):
    """The files of a training run's folder: what `train` writes, what a resume reads back, and what
    ships of it (SHIPPED: reproduce copies them to OUT/training/METHOD-tK, a TrainingRun too)."""

    SHIPPED = ("train.jsonl", "config.toml", "validation.jsonl", "selected.json")

    def __init__(self, root: Path):
        super().__init__(root)
        self.log, self.tb = root / "train.jsonl", root / "tb"
        self.checkpoint, self.model, self.models = root / "checkpoint.pt", root / "model.pt", root / "models"
        self.validation, self.selected = root / "validation.jsonl", root / "selected.json"
        self.finished = root / "finished.json"  # a finished run that kept its model and records, not its checkpoint

    def saved_model(self, updates: int) -> Path:
        """The weights it had after `updates` updates (a candidate to ship): models/uNNNNNN.pt."""
        return self.models / f"u{updates:06d}.pt"

    def validation_run(self, model: Path) -> Path:
        """The folder of a saved model's validation episodes: validation/uNNNNNN."""
        return self.root / "validation" / model.stem


class EvalRun(RunFolder):
    """The files of an evaluation's folder: one method's models on the rooms of one seed."""

    def __init__(self, root: Path):
        super().__init__(root)
        self.records = root / "episodes.jsonl"
        self.source, self.summary, self.gate = root / "source.json", root / "summary.json", root / "gate.json"


class Artifacts:
    """The files of an artifacts folder (reproduce and paper-tables write it; eval, shifts and scale read it) and
    of a tables folder (tables, tables_csv, figure); what only reproduce adds is PipelineFiles, after the divider."""

    def __init__(self, root: Path, models: Path | None = None):
        self.root, self.curves = root, root / "training-curves.png"
        self.models = root / "models" if models is None else models  # METHOD-tK.pt, each trained with seed K
        self.tables, self.tables_csv, self.figure = root / "tables.md", root / "tables.csv", root / "figure-4-1.png"

    def model(self, method: str, train_seed: int) -> Path:
        """Where a learned method's model of one training seed ships: MODELS/METHOD-tK.pt."""
        return self.models / f"{method}-t{train_seed}.pt"

    def shipped(self, method: str) -> list[Path]:
        """A learned method's models in the models folder, by training seed."""
        name = re.compile(rf"{re.escape(method)}-t\d+\.pt")
        return sorted((p for p in self.models.glob(f"{method}-t*.pt") if name.fullmatch(p.name)), key=self.seed_of)

    @staticmethod
    def seed_of(model: Path) -> int:
        """The training seed a model's name says (MODELS/METHOD-tK.pt)."""
        return int(model.stem.rsplit("-t", 1)[1])

    def training(self, model: Path) -> TrainingRun:
        """The training records of a shipped model (TrainingRun.SHIPPED): OUT/training/METHOD-tK."""
        return TrainingRun(self.root / "training" / model.stem)

    def evaluation(self, method: str, seed: int) -> EvalRun:
        """A method's evaluation on the rooms of one seed, every training seed in it: OUT/METHOD-seedS."""
        return EvalRun(self.root / f"{method}-seed{seed}")

    def gif(self, method: str) -> Path:
        """A method's GIF of room 0: OUT/gifs/METHOD.gif."""
        return self.root / "gifs" / f"{method}.gif"


# =====================================================================================
# world
# =====================================================================================
# In: the config's world fields and a (seed, room) pair. Out: a Room (obstacles, target, the robot's pose) drawn from
# that pair alone, its PyBullet scene on the env's own client, the robot's drives with their contacts, and depth scans
# (each ray's distance and what it hit). Skip on a first read: worlds of your own (fenced after sample_room) and the fd
# plumbing that mutes PyBullet's C output.

@contextlib.contextmanager
def _fds_to(target: int, fds: tuple[int, ...]) -> Iterator[None]:
    """Send what C code writes to file descriptors `fds` to the open descriptor `target` for the block."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(fd) for fd in fds]
    except (OSError, ValueError):  # no real fds (e.g. captured by a test runner)
        yield
        return
    try:
        for fd in fds:
            os.dup2(target, fd)
        yield
    finally:
        with contextlib.suppress(Exception):  # C stdio buffers what it printed: flush it here, not at exit
            import ctypes
            ctypes.CDLL(None).fflush(None)
        for fd, copy in zip(fds, saved):
            os.dup2(copy, fd)
            os.close(copy)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level prints on fds 1 and 2 (pybullet's banner and 'argv[0]=' clutter every command)."""
    with open(os.devnull, "wb") as devnull, _fds_to(devnull.fileno(), (1, 2)):
        yield


with _quiet_stdout():
    import pybullet as pb
    from pybullet_utils import bullet_client


ROBOT_LENGTH_M, ROBOT_WIDTH_M, ROBOT_HEIGHT_M = 0.10, 0.06, 0.07  # upstream robot: length (heading), width, height
ROBOT_RADIUS_M = 0.064  # bounding radius used for the configuration space and spawn clearance
# Collision hull: the cylinder around the 0.10 x 0.06 footprint (a bumper ring). Rotation-symmetric,
# so a robot stopped against a wall can still turn away (a box's corners would pin it there).
ROBOT_HULL_RADIUS_M = math.hypot(ROBOT_LENGTH_M / 2, ROBOT_WIDTH_M / 2)
ROBOT_Z_M = ROBOT_HEIGHT_M / 2 + 0.001  # hovering 1 mm: there is no floor body to touch
WALL_THICKNESS_M, WALL_HEIGHT_M = 0.10, 0.10
CONTACT_CUSHION_M = 0.01  # geometric clearance beyond which PyBullet is not asked for contacts (World.collides)
SPAWN_CLEARANCE_M = 0.02  # extra gap around the robot at spawn, so it can turn on the spot
RAY_HEIGHT_M = 0.02  # sensor rays run below the target's top (0.044 m), above the floor
SENSOR_OFFSET_M = ROBOT_LENGTH_M / 2 + 0.001  # sensor sits on the robot's front face
MOVE_STEP_M = 0.01  # collision check spacing while driving (less than half the robot width)
TURN_STEP_DEG = 5.0  # collision check spacing while turning on the spot
ROOM_STREAM, POLICY_STREAM = 0, 1  # independent random streams per (seed, episode)

HIT_NONE, HIT_WALL, HIT_OBSTACLE, HIT_TARGET = 0, 1, 2, 3  # what a sensor ray hit (not map codes)
SCENE_GROUP, ROBOT_GROUP = 1, 2  # PyBullet collision filter groups: sensor rays test SCENE_GROUP only


@dataclass(frozen=True)
class Room:
    """One sampled room: obstacle centres, target centre and the robot's start pose (and a plan's boxes)."""

    obstacles: np.ndarray  # (N, 2) obstacle centres, metres
    target: np.ndarray  # (2,) target centre
    robot_xy: np.ndarray  # (2,) robot centre at spawn
    robot_yaw: float  # robot heading at spawn, radians
    boxes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4)))  # (K, 4) a plan's boxes and
    # interior walls: centre x, y and half-extents x, y, metres (none in the paper's rooms)


def interior_half(cfg: Config) -> tuple[float, float]:
    """Half the interior's width (x) and depth (y), metres: the square room's, or a plan's (layout)."""
    if cfg.layout and cfg.layout != HOUSE:
        return floor_plan(cfg.layout).half_m
    return cfg.room_size_m / 2, cfg.room_size_m / 2


def room_boxes(cfg: Config, room: Room) -> list[tuple[float, float, float, float]]:
    """What the robot can touch but the walls, as axis-aligned boxes (centre x, y, half-extents x, y): the cubes,
    the plan's boxes, the target."""
    h, th = cfg.obstacle_size_m / 2, cfg.target_size_m / 2
    return ([(float(x), float(y), h, h) for x, y in room.obstacles] + [tuple(map(float, b)) for b in room.boxes]
            + [(float(room.target[0]), float(room.target[1]), th, th)])


def _square_distance(points: np.ndarray, centres: np.ndarray, half: float) -> np.ndarray:
    """Euclidean distance from each point (P,2) to each axis-aligned square (N,2) -> (P,N)."""
    d = np.maximum(np.abs(points[:, None, :] - centres[None, :, :]) - half, 0.0)
    return np.hypot(d[..., 0], d[..., 1])


def sample_room(cfg: Config, seed: int, index: int) -> Room:
    """Room `index` of seed `seed`: a function of (seed, index) alone, collision-free by construction."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, ROOM_STREAM]))
    if cfg.layout:
        return layout_room(cfg, rng)
    half, size = cfg.room_size_m / 2, cfg.obstacle_size_m
    n = int(rng.integers(cfg.obstacles_min, cfg.obstacles_max + 1))
    lim = half - cfg.obstacle_gap_m - size / 2
    if n and lim <= 0:
        raise KitError("room_size_m is too small for obstacle_gap_m and obstacle_size_m")
    obstacles = np.zeros((0, 2))
    for _ in range(200 * max(n, 1)):
        if len(obstacles) == n:
            break
        c = rng.uniform(-lim, lim, 2)
        if len(obstacles) == 0 or np.abs(obstacles - c).max(axis=1).min() >= size + cfg.obstacle_gap_m:
            obstacles = np.vstack([obstacles, c])
    if len(obstacles) < n:
        raise KitError(f"could not place {n} obstacles with gap {cfg.obstacle_gap_m} m; "
                       "lower obstacles_max or obstacle_gap_m")

    def spawn(margin: float, away_from: np.ndarray | None = None, away: float = 0.0) -> np.ndarray:
        """A point `margin` from the walls and the obstacles, `away` from away_from."""
        return free_point(rng, (half, half), margin, lambda pt: (
            (not len(obstacles) or _square_distance(pt[None], obstacles, size / 2).min() > margin)
            and (away_from is None or np.hypot(*(pt - away_from)) >= away)),
            "lower obstacles_max or min_target_distance_m")

    robot_xy, yaw = spawn(ROBOT_RADIUS_M + SPAWN_CLEARANCE_M), float(rng.uniform(-math.pi, math.pi))
    target = spawn(cfg.target_size_m / math.sqrt(2) + 0.01, robot_xy, cfg.min_target_distance_m)
    return Room(obstacles=obstacles, target=target, robot_xy=robot_xy, robot_yaw=yaw)


def free_point(rng: np.random.Generator, half: tuple[float, float], margin: float,
               clear: Callable[[np.ndarray], bool], fix: str) -> np.ndarray:
    """A point drawn uniformly at least `margin` inside the walls (x, then y) until `clear` takes it; after 10,000
    draws, KitError saying how to `fix` the room."""
    lim = np.array(half) - margin
    for _ in range(10000):
        if clear(pt := rng.uniform(-lim, lim)):
            return pt
    raise KitError(f"could not place the robot and target in free space; {fix}")


# --- Worlds of your own (not the paper: layout = path/to/plan.toml, or the seeded house) ---
# A plan file (README, "Other worlds: shifted, and your own"): interior_m = [width, depth] inside the outer walls,
# any [[box]] tables (centre_m, half_m: axis-aligned; interior walls are thin ones), an optional [robot] (xy_m,
# yaw_deg) and [target] (xy_m). What is not fixed is drawn per room seed in free space, and the target always lies
# within reach of the robot: the free configuration space at the maps' resolution (8-connected, as the planner) joins
# them (Reach).
PLAN_KEYS = {"interior_m": "[width, depth]", "box": "[[box]] tables", "robot": "[robot]", "target": "[target]"}
HOUSE, HOUSE_SIZE_M = "house", 6.0  # the seeded house (shift house): its outer walls' interior, metres
HOUSE_ROOM_M, HOUSE_CORRIDOR_M = (1.5, 3.0), (0.8, 1.2)  # a room's sides, the corridor's width (wall centre lines)
HOUSE_DOOR_M, HOUSE_WALL_M = (0.4, 0.7), 0.06  # doorway widths (>= 0.3 m), interior wall thickness
HOUSE_CUBES = 3  # at most this many obstacle cubes per room (obstacle_size_m, the gap rule from walls and cubes)
REACH_M = 0.02  # the target is within reach when a free pixel lies this close to its cube's side


@dataclass(frozen=True)
class FloorPlan:
    """A plan file, checked: the interior's half-extents, its boxes, and the spawns it fixes (None: drawn)."""

    half_m: tuple[float, float]
    boxes: np.ndarray  # (K, 4): centre x, y, half-extents x, y
    robot: tuple[np.ndarray, float | None] | None = None  # (xy, yaw in radians or None: drawn)
    target: np.ndarray | None = None


def _pair(value: Any, what: str) -> np.ndarray:
    """Two finite numbers, or KitError naming `what`."""
    if not (isinstance(value, list) and len(value) == 2 and all(map(_finite_number, value))):
        raise KitError(f"{what} must be two numbers, [x, y] in metres; got {value!r}")
    return np.array(value, float)


def _table(value: Any, keys: dict[str, bool], what: str) -> dict[str, Any]:
    """A TOML table with these keys (True: required), or KitError naming the key."""
    if not isinstance(value, dict):
        raise KitError(f"{what} must be a table ({', '.join(keys)})")
    if unknown := sorted(set(value) - set(keys)):
        raise KitError(f"{what}: unknown key '{unknown[0]}' (it holds {', '.join(keys)})")
    if missing := [k for k, required in keys.items() if required and k not in value]:
        raise KitError(f"{what}: no {missing[0]}")
    return value


@functools.cache
def floor_plan(path: str) -> FloorPlan:
    """The plan a file holds, checked (one KitError line naming the key, the box or the spawn)."""
    where = f"plan {path}"
    try:
        data = _table(tomllib.loads(Path(path).read_bytes().decode()), dict.fromkeys(PLAN_KEYS, False), where)
    except FileNotFoundError:
        raise KitError(f"{where}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise KitError(f"{where} is not valid TOML: {exc}") from None
    size = _pair(data.get("interior_m"), f"{where}: interior_m")
    if not ((size >= 1.0) & (size <= 20.0)).all():
        raise KitError(f"{where}: interior_m {size.tolist()} must lie in [1, 20] m a side (what the maps hold)")
    boxes = []
    for i, box in enumerate(data.get("box", [])):
        box = _table(box, {"centre_m": True, "half_m": True}, f"{where}: box {i}")
        centre, half = _pair(box["centre_m"], f"{where}: box {i} centre_m"), _pair(box["half_m"], f"{where}: box {i}")
        if (half <= 0).any() or (np.abs(centre) + half > size / 2 + 1e-9).any():
            raise KitError(f"{where}: box {i} (centre_m {centre.tolist()}, half_m {half.tolist()}) reaches outside "
                           f"the walls (interior {size.tolist()} m, centred on 0, 0) or has no size")
        boxes.append([*centre, *half])
    plan = FloorPlan((float(size[0] / 2), float(size[1] / 2)), np.array(boxes, float).reshape(-1, 4))
    return _fixed_spawns(plan, data, where)


def _fixed_spawns(plan: FloorPlan, data: dict[str, Any], where: str) -> FloorPlan:
    """The plan with the robot and target it fixes, each checked clear of walls, boxes and each other."""
    robot = target = None
    if "robot" in data:
        spec = _table(data["robot"], {"xy_m": True, "yaw_deg": False}, f"{where}: [robot]")
        xy, yaw = _pair(spec["xy_m"], f"{where}: [robot] xy_m"), spec.get("yaw_deg")
        if yaw is not None and not _finite_number(yaw):
            raise KitError(f"{where}: [robot] yaw_deg must be a number of degrees; got {yaw!r}")
        if _clearance(plan.half_m, plan.boxes, xy) <= ROBOT_RADIUS_M + SPAWN_CLEARANCE_M:
            raise KitError(f"{where}: the robot at {xy.tolist()} overlaps a wall or a box")
        robot = (xy, None if yaw is None else math.radians(yaw))
    if "target" in data:
        xy = _pair(_table(data["target"], {"xy_m": True}, f"{where}: [target]")["xy_m"], f"{where}: [target] xy_m")
        if _clearance(plan.half_m, plan.boxes, xy) <= 0.05:
            raise KitError(f"{where}: the target at {xy.tolist()} overlaps a wall or a box")
        if robot is not None and np.hypot(*(xy - robot[0])) <= ROBOT_RADIUS_M + 0.05:
            raise KitError(f"{where}: the robot at {robot[0].tolist()} and the target at {xy.tolist()} overlap")
        target = xy
    plan = dataclasses.replace(plan, robot=robot, target=target)
    if robot is not None and target is not None and not Reach(plan.half_m, plan.boxes, robot[0])(target, 0.022):
        raise KitError(f"{where}: the target at {target.tolist()} cannot be reached from the robot at "
                       f"{robot[0].tolist()} (the free space between them is shut)")
    return plan


def _clearance(half: tuple[float, float], boxes: np.ndarray, xy: np.ndarray) -> float:
    """Distance from a point to the nearest wall face or box (negative outside the interior)."""
    d = np.maximum(np.abs(xy[None] - boxes[:, :2]) - boxes[:, 2:], 0.0)
    return float(min(half[0] - abs(xy[0]), half[1] - abs(xy[1]), *np.hypot(d[:, 0], d[:, 1])))


def layout_room(cfg: Config, rng: np.random.Generator) -> Room:
    """A room of a plan file or of the house: its boxes (and the house's cubes), and the spawns the plan does not fix
    drawn in free space, the target min_target_distance_m from the robot and within its reach (Reach)."""
    if cfg.layout == HOUSE:
        walls, rooms = house_walls(rng, cfg.room_size_m)
        plan = FloorPlan((cfg.room_size_m / 2,) * 2, walls)
        cubes = house_cubes(rng, cfg, rooms)
    else:
        plan, cubes = floor_plan(cfg.layout), np.zeros((0, 2))
    solid = np.vstack([plan.boxes, np.column_stack([cubes, np.full((len(cubes), 2), cfg.obstacle_size_m / 2)])])
    th = cfg.target_size_m / 2
    for _ in range(100):
        xy, yaw = plan.robot or (None, None)
        xy = _free_point(rng, plan.half_m, solid, ROBOT_RADIUS_M + SPAWN_CLEARANCE_M) if xy is None else xy
        yaw, reach = float(rng.uniform(-math.pi, math.pi)) if yaw is None else yaw, Reach(plan.half_m, solid, xy)
        for _ in range(1 if plan.target is not None else 200):
            target = plan.target if plan.target is not None else _free_point(rng, plan.half_m, solid, th * 1.5 + 0.01)
            far = plan.robot is not None and plan.target is not None or (  # (both fixed: the plan's own choice)
                np.hypot(*(target - xy)) >= cfg.min_target_distance_m)
            if far and reach(target, th):
                return Room(obstacles=cubes, target=target, robot_xy=xy, robot_yaw=yaw, boxes=plan.boxes)
        if plan.robot is not None:
            break
    raise KitError(f"layout {cfg.layout}: no target within reach of the robot (the free space is shut or too small)")


def house_cubes(rng: np.random.Generator, cfg: Config, rooms: list[tuple[float, ...]]) -> np.ndarray:
    """Up to HOUSE_CUBES cubes per room of the house, obstacle_gap_m from its walls and from each other."""
    size, cubes = cfg.obstacle_size_m, np.zeros((0, 2))
    for x0, y0, x1, y1 in rooms:
        margin = HOUSE_WALL_M / 2 + cfg.obstacle_gap_m + size / 2
        for _ in range(int(rng.integers(0, HOUSE_CUBES + 1))):
            for _ in range(100):
                c = np.array([rng.uniform(x0 + margin, x1 - margin), rng.uniform(y0 + margin, y1 - margin)])
                if len(cubes) == 0 or np.abs(cubes - c).max(axis=1).min() >= size + cfg.obstacle_gap_m:
                    cubes = np.vstack([cubes, c])
                    break
    return cubes


def _free_point(rng: np.random.Generator, half: tuple[float, float], solid: np.ndarray, margin: float) -> np.ndarray:
    """A point more than `margin` from the walls and every box (free_point)."""
    return free_point(rng, half, margin, lambda pt: _clearance(half, solid, pt) > margin, "the plan leaves none")


class Reach:
    """What the robot at `start` can drive up to: its free configuration space at the maps' resolution (the walls and
    boxes grown by ROBOT_RADIUS_M, 8-connected as the planner); a cube is within reach when a pixel of it lies within
    REACH_M of the cube's sides."""

    def __init__(self, half: tuple[float, float], boxes: np.ndarray, start: np.ndarray):
        self.cols = (np.arange(int(2 * half[0] * PIXELS_PER_M)) + 0.5) / PIXELS_PER_M - half[0]
        self.rows = half[1] - (np.arange(int(2 * half[1] * PIXELS_PER_M)) + 0.5) / PIXELS_PER_M
        free = ((half[0] - np.abs(self.cols[None, :]) > ROBOT_RADIUS_M)
                & (half[1] - np.abs(self.rows[:, None]) > ROBOT_RADIUS_M))
        for bx, by, bhx, bhy in boxes:  # each box on its own window of the grid
            r, c = self._window(by, bhy + ROBOT_RADIUS_M, self.rows), self._window(bx, bhx + ROBOT_RADIUS_M, self.cols)
            dx = np.maximum(np.abs(self.cols[c][None, :] - bx) - bhx, 0)
            dy = np.maximum(np.abs(self.rows[r][:, None] - by) - bhy, 0)
            free[r, c] &= np.hypot(dx, dy) > ROBOT_RADIUS_M
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
        at = labels[int((half[1] - start[1]) * PIXELS_PER_M), int((start[0] + half[0]) * PIXELS_PER_M)]
        self.mine = (labels == at) & (at > 0)

    @staticmethod
    def _window(centre: float, half: float, axis: np.ndarray) -> slice:
        inside = np.nonzero(np.abs(axis - centre) <= half)[0]
        return slice(int(inside[0]), int(inside[-1]) + 1) if inside.size else slice(0, 0)

    def __call__(self, goal: np.ndarray, goal_half: float) -> bool:
        reach = goal_half + ROBOT_RADIUS_M + REACH_M
        return bool(self.mine[self._window(goal[1], reach, self.rows), self._window(goal[0], reach, self.cols)].any())


def house_walls(rng: np.random.Generator, size_m: float) -> tuple[np.ndarray, list[tuple[float, ...]]]:
    """A seeded house: a corridor of HOUSE_CORRIDOR_M across the square, a strip of rooms on each side (2-3 rooms of
    HOUSE_ROOM_M a side each), a doorway from every room to the corridor and, by a coin, one to the next room; turned
    a quarter by a coin. (interior wall boxes (K, 4), rooms as (x0, y0, x1, y1))."""
    lo, hi = HOUSE_ROOM_M
    half, corridor = size_m / 2, float(rng.uniform(*HOUSE_CORRIDOR_M))
    left = float(rng.uniform(max(lo, size_m - corridor - hi), min(hi, size_m - corridor - lo)))
    xa, xb = -half + left, -half + left + corridor  # the corridor's walls
    walls, rooms = [], []
    for x0, x1, at in ((-half, xa, xa), (xb, half, xb)):  # each strip: its rooms along y, their doors
        ys = _house_cuts(rng, size_m)
        doors = []
        for y0, y1 in zip(ys[:-1], ys[1:]):
            rooms.append((x0, y0, x1, y1))
            doors.append(_doorway(rng, y0, y1))
        walls += _wall_boxes(0, at, -half, half, doors)
        for y in ys[1:-1]:  # between two rooms of the strip
            walls += _wall_boxes(1, y, x0, x1, [_doorway(rng, x0, x1)] if rng.random() < 0.5 else [])
    walls, rooms = np.array(walls, float).reshape(-1, 4), [tuple(map(float, r)) for r in rooms]
    if rng.random() < 0.5:  # the corridor across y instead: swap x and y
        walls, rooms = walls[:, [1, 0, 3, 2]], [(y0, x0, y1, x1) for x0, y0, x1, y1 in rooms]
    return walls, rooms


def _house_cuts(rng: np.random.Generator, length: float) -> list[float]:
    """Where a strip's rooms meet: 2 or 3 rooms of HOUSE_ROOM_M along it (2 only when two fit), ends included."""
    lo, hi = HOUSE_ROOM_M
    if length <= 2 * hi and (length < 3 * lo or rng.random() < 0.5):
        first = float(rng.uniform(max(lo, length - hi), min(hi, length - lo)))
        return [-length / 2, -length / 2 + first, length / 2]
    first = float(rng.uniform(lo, min(hi, length - 2 * lo)))
    second = float(rng.uniform(max(lo, length - first - hi), min(hi, length - first - lo)))
    return [-length / 2, -length / 2 + first, -length / 2 + first + second, length / 2]


def _doorway(rng: np.random.Generator, a: float, b: float) -> tuple[float, float]:
    """A doorway of HOUSE_DOOR_M within [a, b], 0.15 m from either end."""
    width = float(rng.uniform(*HOUSE_DOOR_M))
    mid = float(rng.uniform(a + 0.15 + width / 2, b - 0.15 - width / 2))
    return mid - width / 2, mid + width / 2


def _wall_boxes(axis: int, at: float, b0: float, b1: float,
               doors: list[tuple[float, float]]) -> list[tuple[float, ...]]:
    """A wall on the line x = at (axis 0) or y = at (axis 1) from b0 to b1, with gaps at its doorways, as boxes."""
    edges = [b0, *(e for d in sorted(doors) for e in d), b1]
    boxes = [(at, (s0 + s1) / 2, HOUSE_WALL_M / 2, (s1 - s0) / 2) for s0, s1 in zip(edges[::2], edges[1::2]) if s1 > s0]
    return boxes if axis == 0 else [(y, x, hy, hx) for x, y, hx, hy in boxes]


class World:
    """The PyBullet side: an explicit DIRECT client holding walls, obstacles, target and robot."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        with _quiet_stdout():
            self.client = bullet_client.BulletClient(connection_mode=pb.DIRECT)
        self.xy, self.yaw = np.zeros(2), 0.0
        self.body_stale = False  # the robot body lags the pose (synced before a contact query needs it)
        self.ray_offsets = np.deg2rad(np.linspace(-cfg.sensor_fov_deg / 2, cfg.sensor_fov_deg / 2, cfg.sensor_rays))

    def load(self, room: Room) -> None:
        """Rebuild the scene for a room (resetSimulation keeps no state between episodes)."""
        c, cfg = self.client, self.cfg
        c.resetSimulation()
        (hx, hy), t = interior_half(cfg), WALL_THICKNESS_M
        self.half = (hx, hy)
        wall_half = [[hx + t, t / 2, WALL_HEIGHT_M / 2]] * 2 + [[t / 2, hy + t, WALL_HEIGHT_M / 2]] * 2
        wall_pos = [[0, hy + t / 2, WALL_HEIGHT_M / 2], [0, -hy - t / 2, WALL_HEIGHT_M / 2],
                    [hx + t / 2, 0, WALL_HEIGHT_M / 2], [-hx - t / 2, 0, WALL_HEIGHT_M / 2]]
        walls = c.createCollisionShapeArray([pb.GEOM_BOX] * 4, halfExtents=wall_half, collisionFramePositions=wall_pos)
        self.static_ids = [c.createMultiBody(0, walls)]
        if n := len(room.obstacles):
            h = cfg.obstacle_size_m / 2
            shape = c.createCollisionShapeArray([pb.GEOM_BOX] * n, halfExtents=[[h, h, h]] * n,
                                                collisionFramePositions=[[x, y, h] for x, y in room.obstacles])
            self.static_ids.append(c.createMultiBody(0, shape))
        if k := len(room.boxes):
            shape = c.createCollisionShapeArray([pb.GEOM_BOX] * k, halfExtents=[[hx_, hy_, WALL_HEIGHT_M / 2] for
                                                                              _, _, hx_, hy_ in room.boxes],
                                                collisionFramePositions=[[x, y, WALL_HEIGHT_M / 2] for x, y, _, _ in
                                                                         room.boxes])
            self.static_ids.append(c.createMultiBody(0, shape))
        self.boxes = room_boxes(cfg, room)  # what the robot can touch but the walls: see collides
        self.clear = (0.0, 0.0, -1.0)  # (x, y, r): no contact is possible within r of (x, y); none known yet
        th = cfg.target_size_m / 2
        self.target_id = c.createMultiBody(0, c.createCollisionShape(pb.GEOM_BOX, halfExtents=[th, th, th]),
                                           basePosition=[room.target[0], room.target[1], th])
        self.robot_id = c.createMultiBody(
            0, c.createCollisionShape(pb.GEOM_CYLINDER, radius=ROBOT_HULL_RADIUS_M, height=ROBOT_HEIGHT_M))
        # The sensor sits inside the robot's hull (0.051 < 0.058 m): in some poses Bullet takes rays leaving it for hits
        # at 0 m (phantom obstacles under the robot), so rays test the scene only; getClosestPoints ignores the filter.
        for body in (*self.static_ids, self.target_id):
            c.setCollisionFilterGroupMask(body, -1, SCENE_GROUP, SCENE_GROUP | ROBOT_GROUP)
        c.setCollisionFilterGroupMask(self.robot_id, -1, ROBOT_GROUP, SCENE_GROUP)
        self.set_pose(room.robot_xy, room.robot_yaw)

    def set_pose(self, xy: np.ndarray, yaw: float) -> None:
        """Teleport the robot (kinematic driving: motion is a sequence of checked poses); its body lags (body_stale)."""
        self.xy, self.yaw, self.body_stale = np.asarray(xy, dtype=float).copy(), float(yaw), True

    def _sync_body(self) -> None:
        if self.body_stale:
            self.client.resetBasePositionAndOrientation(self.robot_id, [self.xy[0], self.xy[1], ROBOT_Z_M],
                                                        (0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)))
            self.body_stale = False

    def collides(self) -> bool:
        """True when the robot touches a wall, an obstacle or the target (a PyBullet contact). A pose in the disk
        `clear` skips the query (no contact): a command's ~60 checked poses mostly lie in one such disk."""
        cx, cy, r = self.clear
        if math.hypot(self.xy[0] - cx, self.xy[1] - cy) < r:
            return False
        x, y = float(self.xy[0]), float(self.xy[1])
        gap = min(self.half[0] - abs(x), self.half[1] - abs(y))  # to the nearest wall face, box or target (any yaw)
        for sx, sy, hx, hy in self.boxes:
            gap = min(gap, math.hypot(max(abs(x - sx) - hx, 0.0), max(abs(y - sy) - hy, 0.0)))
        free = gap - ROBOT_HULL_RADIUS_M - CONTACT_CUSHION_M
        self.clear = (x, y, free)
        if free > 0:
            return False
        self._sync_body()
        return any(self.client.getClosestPoints(self.robot_id, b, 0.0) for b in (*self.static_ids, self.target_id))

    def contact_points(self) -> np.ndarray:
        """World (x, y) of every point where the robot touches something (on the touched body), (K, 2)."""
        self._sync_body()
        c = self.client
        pts = [p[6][:2] for b in (*self.static_ids, self.target_id) for p in c.getClosestPoints(self.robot_id, b, 0.0)]
        return np.array(pts, float).reshape(-1, 2)

    def cast(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """One depth scan: (hit distance per ray, what each ray hit, ray angles, origin) from the pose."""
        r = self.cfg.sensor_range_m
        angles = self.yaw + self.ray_offsets
        origin = self.xy + SENSOR_OFFSET_M * np.array([math.cos(self.yaw), math.sin(self.yaw)])
        start = np.tile([origin[0], origin[1], RAY_HEIGHT_M], (len(angles), 1))
        end = start.copy()
        end[:, :2] += r * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        hits = self.client.rayTestBatch(start, end, collisionFilterMask=SCENE_GROUP)  # (arrays: no list copies)
        frac = np.fromiter((h[2] for h in hits), float, len(hits))
        ids = np.fromiter((h[0] for h in hits), np.int64, len(hits))
        what = np.where(ids == self.target_id, HIT_TARGET, np.where(
            ids == self.static_ids[0], HIT_WALL, np.where(ids >= 0, HIT_OBSTACLE, HIT_NONE)))
        return frac * r, what, angles, origin

    def close(self) -> None:
        """Disconnect this environment's PyBullet client."""
        with contextlib.suppress(Exception):
            self.client.disconnect()


# =====================================================================================
# sensing and maps
# =====================================================================================
# In: depth scans and the robot's pose. Out: the global overhead map, configuration space and VFM, the shortest-path
# distances from the robot, and the local state (the network's 128 x 128 px channels). Skip on a first read: Plan.

LOCAL_CENTRE_PX = LOCAL_PX // 2  # the robot sits at local pixel (64, 64), heading up
MAP_MARGIN_M = 0.75  # grid margin outside the room, so every rotated local crop stays inside it
PLAN_HALF_PX = int(math.ceil(LOCAL_HALF_M * math.sqrt(2) * PIXELS_PER_M)) + 1  # planning window half-size
DIST_CAP_M = 1.5  # shortest-path channel value for unreachable pixels
PLAN_ALL_REACHABLE = np.ones((2 * PLAN_HALF_PX + 1,) * 2, bool)  # a window where nothing is sealed off
PLAN_ALL_REACHABLE.setflags(write=False)
UNKNOWN, FLOOR, OBSTACLE, TARGET = 0, 1, 2, 3  # overhead segmentation classes
ROBOT_CODE = 4  # overhead code of the robot's own footprint in the local state
OVERHEAD_LEVELS = np.array([0.0, 0.25, 0.5, 0.75, 1.0], dtype=np.float32)  # channel value per code
VFM_CHANNEL = 2  # decoded state channels: overhead, robot disk, [VFM], distance


def _disk_offsets(radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The (row, col) offsets from its centre of a disk's pixels (the robot's; FRONTIER's dropped goals)."""
    r = int(math.ceil(radius_px))
    dr, dc = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dr ** 2 + dc ** 2 <= radius_px ** 2
    return dr[keep], dc[keep]


CSPACE_DISK = _disk_offsets(ROBOT_RADIUS_M * PIXELS_PER_M)
# The robot's disk as a centred boolean structuring element for ndimage, for dilating the reachable set:
ROBOT_FOOTPRINT = np.zeros((2 * int(np.abs(CSPACE_DISK[0]).max()) + 1,) * 2, bool)
ROBOT_FOOTPRINT[CSPACE_DISK[0] + len(ROBOT_FOOTPRINT) // 2, CSPACE_DISK[1] + len(ROBOT_FOOTPRINT) // 2] = True

# Local-frame coordinates of the local map's pixel centres: forward (up) and right, metres.
_LOCAL_IDX = np.arange(LOCAL_PX)
LOCAL_FWD_M = np.repeat(((LOCAL_CENTRE_PX - _LOCAL_IDX) / PIXELS_PER_M)[:, None], LOCAL_PX, axis=1)
LOCAL_RIGHT_M = np.repeat(((_LOCAL_IDX - LOCAL_CENTRE_PX) / PIXELS_PER_M)[None, :], LOCAL_PX, axis=0)
LOCAL_ROBOT_DISK = np.hypot(LOCAL_FWD_M, LOCAL_RIGHT_M) <= ROBOT_RADIUS_M
LOCAL_ROBOT_BOX = (np.abs(LOCAL_FWD_M) <= ROBOT_LENGTH_M / 2) & (np.abs(LOCAL_RIGHT_M) <= ROBOT_WIDTH_M / 2)


def clamp(v: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """np.clip(v, lo, hi) of integer indices, without np.clip's Python wrapper (about 10 us a call)."""
    return np.minimum(np.maximum(v, lo), hi)


def wrap_angle(rad: Any) -> Any:
    """Angles (a float or an array) wrapped into [-pi, pi): the signed way round, the shorter one."""
    return (rad + math.pi) % (2 * math.pi) - math.pi


def local_to_world(xy: np.ndarray, yaw: float, fwd: Any, right: Any) -> np.ndarray:
    """World (x, y) (..., 2) of points `fwd` metres ahead of and `right` metres right of a pose."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.stack([xy[0] + fwd * cy + right * sy, xy[1] + fwd * sy - right * cy], axis=-1)


def line_pixels(sr: int, sc: int, gr: np.ndarray, gc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of the straight line from (sr, sc) to each end (G,): Bresenham's, as skimage.draw.line
    draws them, in closed form for all ends at once: (rows, cols), (G, L), a shorter line's last pixel
    repeated. The straight-line test of path_to and of lines_clear (the idle mask's), so both agree."""
    dr, dc = gr - sr, gc - sc
    steep = np.abs(dr) > np.abs(dc)
    major, minor = np.where(steep, np.abs(dr), np.abs(dc)), np.where(steep, np.abs(dc), np.abs(dr))
    i = np.minimum(np.arange(int(major.max(initial=0)) + 1)[None, :], major[:, None])
    off = (2 * minor[:, None] * i + major[:, None]) // np.maximum(2 * major[:, None], 1)
    return (sr + np.sign(dr)[:, None] * np.where(steep[:, None], i, off),  # rows
            sc + np.sign(dc)[:, None] * np.where(steep[:, None], off, i))  # cols


def octile_distance(size: int, start: tuple[int, int]) -> np.ndarray:
    """Closed-form plan_costs field (up to rounding) of an empty size x size window: 8-connected px from `start`."""
    dr, dc = np.abs(np.arange(size) - start[0])[:, None], np.abs(np.arange(size) - start[1])[None, :]
    lo, hi = np.minimum(dr, dc), np.maximum(dr, dc)
    return (hi - lo) + math.sqrt(2) * lo


# The planner, as specified: scikit-image's MCP_Geometric(costs, fully_connected=True) over the robot's planning window,
# costs 1 on free pixels and inf on the configuration space (a step: 1 or sqrt 2), find_costs() from the robot's pixel
# for the shortest-path channel and traceback() for a goal's path; a tie keeps the first parent its heap found. Maps and
# its Plan call the compiled kernels at the end of this half (plan_costs, plan_distances, plan_path, PlanSearch; dilate
# for ndimage's binary_dilation), which equal them bit for bit (tests/test_planner.py).


class Maps:
    """The agent's global maps (overhead segmentation, configuration space, VFM) and its planner."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        hx, hy = interior_half(cfg)
        self.extent_m = max(hx, hy) + MAP_MARGIN_M  # (a square grid: the rotated local crops need no other case)
        self.n = int(math.ceil(2 * self.extent_m * PIXELS_PER_M))
        centres = -self.extent_m + (np.arange(self.n) + 0.5) / PIXELS_PER_M
        self.col_x, self.row_y = centres, -centres  # x of each column's pixel centres, y of each row's (row 0: top, +y)
        in_rows, in_cols = np.abs(centres) < hy, np.abs(centres) < hx
        self.room = in_rows[:, None] & in_cols[None, :]  # G: the interior's pixels, boxes included
        self.room_px = int(self.room.sum())
        self.room_span = tuple(int(i) for inside in (in_rows, in_cols)  # G's rows and cols: r0, r1, c0, c1
                               for i in (np.argmax(inside), len(inside) - np.argmax(inside[::-1])))
        self.seg, self.vfm = np.zeros((self.n, self.n), np.uint8), np.zeros((self.n, self.n), np.uint16)
        self.cspace, self.seen_action = np.zeros((self.n, self.n), bool), np.zeros((self.n, self.n), bool)
        self.plan = Plan(self, (0, 0), np.zeros((1, 1), bool), (0, 0), np.zeros((1, 1)), np.ones((1, 1), bool))
        self.reset()

    def reset(self) -> None:
        """Forget everything: a new episode starts with no map."""
        for a in (self.seg, self.cspace, self.vfm, self.seen_action):  # (seg: all UNKNOWN, 0)
            a.fill(0)
        self._box = [self.n, 0, self.n, 0]  # bounding box of seen_action: r0, r1, c0, c1
        self.scans = 0

    def to_grid(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous global (row, col) of world points (..., 2): pixel (r, c) spans [r, r + 1)."""
        xy = np.asarray(xy, dtype=float)
        return (self.extent_m - xy[..., 1]) * PIXELS_PER_M, (xy[..., 0] + self.extent_m) * PIXELS_PER_M

    def to_px(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global (row, col) of world points (..., 2), clipped to the grid."""
        row, col = (np.floor(v).astype(np.int64) for v in self.to_grid(xy))
        return clamp(row, 0, self.n - 1), clamp(col, 0, self.n - 1)

    def to_world(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """World (x, y) of pixel centres."""
        return np.stack([self.col_x[col], self.row_y[row]], axis=-1)

    def integrate_scan(self, dist: np.ndarray, what: np.ndarray, angles: np.ndarray,
                       origin: np.ndarray, yaw: float) -> None:
        """Mark one scan: floor up to each ray's hit, hit pixels by class (`what`: HIT_*); only the touched window."""
        self.scans += 1
        half_fov = math.radians(self.cfg.sensor_fov_deg) / 2
        step = 2 * half_fov / (len(dist) - 1)
        r0, r1, c0, c1 = self.sector_window(origin, yaw, half_fov + step / 2, float(dist.max()))
        dy, dx = self.row_y[r0:r1, None] - origin[1], self.col_x[None, c0:c1] - origin[0]
        rho = np.hypot(dx, dy)
        bearing = wrap_angle(np.arctan2(dy, dx) - yaw)
        ray = clamp(np.rint((bearing + half_fov) / step).astype(np.int64), 0, len(dist) - 1)
        visible = (np.abs(bearing) <= half_fov + step / 2) & (rho <= dist[ray])
        seg = self.seg[r0:r1, c0:c1]
        seg[visible & (seg == UNKNOWN)] = FLOOR  # free never overwrites a seen obstacle
        self.seen_action[r0:r1, c0:c1] |= visible
        struck = what != HIT_NONE
        if struck.any():
            d = dist[struck] + 0.5 / PIXELS_PER_M  # a hit, pushed half a pixel along its ray, lies inside what it hit
            pts = origin + d[:, None] * np.stack([np.cos(angles[struck]), np.sin(angles[struck])], axis=1)
            hr, hc = self.to_px(pts)
            cls = np.where(what[struck] == HIT_TARGET, TARGET, OBSTACLE).astype(np.uint8)  # walls: obstacles
            fresh = (self.seg[hr, hc] != OBSTACLE) & (self.seg[hr, hc] != TARGET)
            self.seg[hr, hc] = np.maximum(self.seg[hr, hc], cls)
            self.seen_action[hr, hc] = True
            if fresh.any():
                self._stamp_cspace(hr[fresh], hc[fresh])
            r0, r1 = min(r0, int(hr.min())), max(r1, int(hr.max()) + 1)
            c0, c1 = min(c0, int(hc.min())), max(c1, int(hc.max()) + 1)
        b = self._box
        self._box = [min(b[0], r0), max(b[1], r1), min(b[2], c0), max(b[3], c1)]

    def sector_window(self, origin: np.ndarray, yaw: float, half: float, radius: float) -> tuple[int, int, int, int]:
        """Rows r0:r1, cols c0:c1 holding every pixel centre of a circular sector (apex `origin`, axis `yaw`,
        half-angle `half`, `radius`), with 2 px to spare: the bounding box of its apex, the ends of its arc and the
        arc's extreme points (a pixel outside is outside the sector, whatever the rounding of its bearing)."""
        axes = [k * math.pi / 2 for k in range(4) if abs(wrap_angle(k * math.pi / 2 - yaw)) <= half]
        rims = [yaw - half, yaw + half, *axes]
        xs = [float(origin[0])] + [float(origin[0]) + radius * math.cos(a) for a in rims]
        ys = [float(origin[1])] + [float(origin[1]) + radius * math.sin(a) for a in rims]
        (ra, rb), (ca, cb) = self.to_grid(np.array([[min(xs), max(ys)], [max(xs), min(ys)]]))
        r0, r1 = max(int(math.floor(ra)) - 2, 0), min(int(math.floor(rb)) + 3, self.n)
        c0, c1 = max(int(math.floor(ca)) - 2, 0), min(int(math.floor(cb)) + 3, self.n)
        return r0, max(r1, r0), c0, max(c1, c0)

    def _stamp_cspace(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Dilate only the newly seen obstacle pixels by the robot radius (no whole-map dilation)."""
        dr, dc = CSPACE_DISK
        rr, cc = clamp(rows[:, None] + dr[None, :], 0, self.n - 1), clamp(cols[:, None] + dc[None, :], 0, self.n - 1)
        self.cspace[rr, cc] = True

    def end_action(self) -> tuple[int, np.ndarray]:
        """Fold this action's seen pixels into the VFM: (new pixel count, updated counts of re-seen)."""
        r0, r1, c0, c1 = self._box
        if r1 <= r0 or c1 <= c0:
            return 0, np.zeros(0, np.uint16)
        win = (slice(r0, r1), slice(c0, c1))
        seen = self.seen_action[win] & self.room[win]
        vfm = self.vfm[win]
        before = vfm[seen]
        vfm[seen] = np.minimum(before.astype(np.int64) + 1, np.iinfo(np.uint16).max).astype(np.uint16)
        self.seen_action[win] = False
        self._box = [self.n, 0, self.n, 0]
        return int((before == 0).sum()), before[before > 0] + 1

    def mark_contact(self, points: np.ndarray) -> None:
        """A bump: the touched points, seen or not (e.g. beside the robot), become known obstacle in seg and cspace."""
        if len(points) == 0:
            return
        rows, cols = self.to_px(points)
        fresh = (self.seg[rows, cols] != OBSTACLE) & (self.seg[rows, cols] != TARGET)
        self.seg[rows[fresh], cols[fresh]] = OBSTACLE
        self._stamp_cspace(rows, cols)

    def blocked_at(self, xy: np.ndarray) -> bool:
        """True when a point lies in the configuration space (the robot there would be too close)."""
        return bool(self.cspace[self.to_px(xy)])

    def passable(self, xy: np.ndarray, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, tuple[int, int]]:
        """The configuration space over rows r0:r1, cols c0:c1 as `blocked`, and the robot's pixel in it. A robot in it
        (bumped) leaves by pixels no closer to the obstacle: freeing all its disk lets the next path graze the face."""
        row, col = (int(v) for v in self.to_px(xy))
        blocked = self.cspace[r0:r1, c0:c1].copy()
        if self.blocked_at(xy):  # free the pixels of its disk no closer to a known obstacle than its own
            dr, dc = CSPACE_DISK
            reach = 2 * int(math.ceil(ROBOT_RADIUS_M * PIXELS_PER_M)) + 1
            a0, b0 = max(row - reach, 0), max(col - reach, 0)
            win = self.seg[a0:row + reach + 1, b0:col + reach + 1]
            orow, ocol = np.nonzero((win == OBSTACLE) | (win == TARGET))
            rr, cc = clamp(row + dr, 0, self.n - 1), clamp(col + dc, 0, self.n - 1)
            if orow.size:
                d2 = (rr[:, None] - orow[None, :] - a0) ** 2 + (cc[:, None] - ocol[None, :] - b0) ** 2
                keep = d2.min(axis=1) >= ((row - orow - a0) ** 2 + (col - ocol - b0) ** 2).min()
                rr, cc = rr[keep], cc[keep]
            inside = (rr >= r0) & (rr < r1) & (cc >= c0) & (cc < c1)
            blocked[rr[inside] - r0, cc[inside] - c0] = False
        return blocked, (row - r0, col - c0)

    def plan_from(self, xy: np.ndarray, goals: bool = True) -> "Plan":
        """Shortest-path costs from the robot over a window holding every reachable goal: the Plan the step's state,
        mask and command read (goals: spatial actions name goal pixels, so which are reachable is found too)."""
        row, col = (int(v) for v in self.to_px(xy))
        size = 2 * PLAN_HALF_PX + 1
        r0, c0 = (min(max(v - PLAN_HALF_PX, 0), self.n - size) for v in (row, col))
        blocked, start = self.passable(xy, r0, r0 + size, c0, c0 + size)
        searched = blocked.any()  # else nothing known blocks: every straight line is clear, no search needed
        costs = plan_distances(blocked, *start) if searched else octile_distance(size, start)
        # reach: goals the robot's disk covers from a pixel with a path: a known obstacle's face, not behind or inside
        reach = dilate(np.isfinite(costs), ROBOT_DISK_WIDTHS) if goals and searched else PLAN_ALL_REACHABLE
        self.plan = Plan(self, (r0, c0), blocked, start, costs, reach)
        return self.plan

    def local_state(self, xy: np.ndarray, yaw: float) -> "LocalState":
        """The robot-centred, heading-up 128x128 crops, compactly: overhead codes, VFM, distance."""
        rows, cols = self.to_px(local_to_world(xy, yaw, LOCAL_FWD_M, LOCAL_RIGHT_M))
        overhead = self.seg[rows, cols]
        overhead[LOCAL_ROBOT_BOX] = ROBOT_CODE
        plan = self.plan
        (r0, c0), size = plan.window, plan.costs.shape[0]
        wr, wc = clamp(rows - r0, 0, size - 1), clamp(cols - c0, 0, size - 1)
        dist = plan.costs[wr, wc]
        dist = np.where(np.isfinite(dist), np.minimum(dist / PIXELS_PER_M, DIST_CAP_M), DIST_CAP_M)
        return LocalState(overhead, self.vfm[rows, cols], dist.astype(np.float16), plan.reach[wr, wc])


class Plan:
    """Planning from one pose (Maps.plan_from): its window (corner in the global grid), blocked pixels, robot's pixel,
    shortest-path costs from there and reachable goal pixels; paths are searched only as far as asked (PlanSearch)."""

    def __init__(self, maps: "Maps", window: tuple[int, int], blocked: np.ndarray, start: tuple[int, int],
                 costs: np.ndarray, reach: np.ndarray):
        self.maps, self.window, self.blocked, self.start = maps, window, blocked, start
        self.costs, self.reach = costs, reach
        self._finite: np.ndarray | None = None  # pixels with a path (nearest_finite, made when first needed)
        self._paths: dict[tuple[int, int], np.ndarray] = {}  # _corners per end (the idle mask asks for each end often)

    def lines_clear(self, goals_xy: np.ndarray) -> np.ndarray:
        """For goals (G, 2): True where path_to drives straight there (no blocked pixel on their line_pixels)."""
        gr, gc = (v - o for v, o in zip(self.maps.to_px(goals_xy), self.window))
        return ~self.blocked[line_pixels(*self.start, gr, gc)].any(axis=1)

    def short_plans(self, xy: np.ndarray, yaw: float, goals: np.ndarray,
                    shorter_than_m: float = math.inf) -> tuple[np.ndarray, list[list[tuple[float, float]]]]:
        """planned_turns of path_to + truncate_path (what plan_command plans) for goals (G, 2) near the robot whose
        straight line is blocked: (travel, turns), nearest reachable pixels found at once. A goal whose path's cost or
        straight line shows it travels at least `shorter_than_m` gets travel inf, no turns and no path (the path runs
        from the robot's pixel to its end's through pixel centres, so the truncated one is shorter by at most two
        half-diagonals and a robot radius; it is no shorter than the robot-to-end line, less the truncation)."""
        r0, c0 = self.window
        gr, gc = (v - o for v, o in zip(self.maps.to_px(goals), (r0, c0)))
        reach = np.isfinite(self.costs[gr, gc])
        er, ec = gr.copy(), gc.copy()
        if not reach.all():
            er[~reach], ec[~reach] = self.nearest_finite(gr[~reach], gc[~reach])
        last = np.where(reach[:, None], goals, self.maps.to_world(er + r0, ec + c0))  # where each path ends
        line_m = np.hypot(*(last - xy).T) - np.maximum(ROBOT_RADIUS_M - np.hypot(*(last - goals).T), 0.0)
        at_least_m = np.maximum((self.costs[er, ec] - SHORT_PLAN_SLACK_PX) / PIXELS_PER_M - ROBOT_RADIUS_M,
                                line_m - SHORT_PLAN_SLACK_M)
        planned = at_least_m < shorter_than_m
        travel, legs = np.full(len(goals), math.inf), [[] for _ in goals]
        if planned.any():  # (one search as far as the farthest)
            self._search.take(np.stack([er[planned], ec[planned]], axis=1))
        for n in np.flatnonzero(planned).tolist():
            g, pts = goals[n], self._corners((int(er[n]), int(ec[n])))
            last = g if reach[n] else pts[-1]
            wps = truncate_path(xy, [*pts[:-1], last], max(ROBOT_RADIUS_M - float(np.hypot(*(last - g))), 0.0))
            travel[n], legs[n] = planned_turns(xy, yaw, wps, g if not wps else None)
        return travel, legs

    def _corners(self, end: tuple[int, int]) -> np.ndarray:
        """World points of the shortest path's turns to a planning pixel, its end included (kept per plan: _paths)."""
        if end not in self._paths:
            path = self._search.path(end)  # (K, 2), from the start to `end`
            if len(path) > 2:
                turn = np.any(np.diff(path[1:], axis=0) != np.diff(path[:-1], axis=0), axis=1)
                path = np.vstack([path[1:-1][turn], path[-1:]])
            else:
                path = path[-1:]
            self._paths[end] = self.maps.to_world(path[:, 0] + self.window[0], path[:, 1] + self.window[1])
        return self._paths[end]

    @functools.cached_property
    def _search(self) -> PlanSearch:
        """The paths' search of this plan, started when first asked."""
        return PlanSearch(self.blocked, self.start)

    def nearest_finite(self, gr: np.ndarray, gc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For planning pixels (G,): the pixel with a path nearest to each (row-major first among equals). The start has
        a path, so each lies within its distance from the start: only the box of those disks is searched."""
        if self._finite is None:
            self._finite = np.isfinite(self.costs)
        sr, sc = self.start
        h = np.ceil(np.hypot(gr - sr, gc - sc)).astype(np.int64) + 1
        a0, b0 = max(int((gr - h).min()), 0), max(int((gc - h).min()), 0)
        fr, fc = np.nonzero(self._finite[a0:int((gr + h).max()) + 1, b0:int((gc + h).max()) + 1])
        k = np.argmin((fr[None, :] + a0 - gr[:, None]) ** 2 + (fc[None, :] + b0 - gc[:, None]) ** 2, axis=1)
        return fr[k] + a0, fc[k] + b0

    def path_to(self, goal_xy: np.ndarray) -> tuple[list[np.ndarray], float]:
        """Waypoints to the goal (straight if clear, else the 8-connected shortest path) and the
        distance from the path's end to the goal (non-zero when the goal itself is unreachable)."""
        gr, gc = (int(v) - o for v, o in zip(self.maps.to_px(goal_xy), self.window))
        if not (0 <= gr < self.blocked.shape[0] and 0 <= gc < self.blocked.shape[1]):
            raise ValueError("goal outside the planning window")
        if not self.blocked[line_pixels(*self.start, np.array([gr]), np.array([gc]))].any():
            return [np.asarray(goal_xy, float)], 0.0
        end = (gr, gc) if np.isfinite(self.costs[gr, gc]) else tuple(
            int(v[0]) for v in self.nearest_finite(np.array([gr]), np.array([gc])))
        pts = self._corners(end).copy()
        end_xy = pts[-1] if end != (gr, gc) else np.asarray(goal_xy, float)
        pts[-1] = end_xy
        return list(pts), float(np.hypot(*(end_xy - goal_xy)))


@dataclass(frozen=True)
class LocalState:
    """One local state as stored (about 80 KB): what the network sees is decode_states() of it."""

    overhead: np.ndarray  # (..., 128, 128) uint8 codes: unknown, floor, obstacle, target, robot
    vfm: np.ndarray  # (..., 128, 128) uint16 visit counts
    distance: np.ndarray  # (..., 128, 128) float16 shortest-path distance from the robot, metres
    reachable: np.ndarray  # (..., 128, 128) bool: the planner can bring the robot's disk over the pixel


def decode_states(overhead: np.ndarray, vfm: np.ndarray | None, distance: np.ndarray) -> np.ndarray:
    """State channels (..., C, 128, 128) float32: overhead, robot disk, [VFM], distance."""
    robot = np.broadcast_to(LOCAL_ROBOT_DISK.astype(np.float32), overhead.shape)
    chans = [OVERHEAD_LEVELS[overhead], robot] + ([vfm.astype(np.float32)] if vfm is not None else [])
    return np.stack(chans + [distance.astype(np.float32)], axis=-3)


# =====================================================================================
# actions, rewards and metrics
# =====================================================================================
# In: an action (a local-map pixel or a steering heading), the maps and pose. Out: the valid-action mask, the command's
# motion (straight, or a planned path), the step's reward (exploration minus revisit penalty, or the collision penalty),
# the episode's GRER, CE and PE. Skip on a first read: the idle mask (Deviations 23) and its view geometry (fenced).

NO_MOVE_M, NO_TURN_DEG = 0.005, 1.0  # less than this travelled and less than this turned is "no movement"
# Loops, and what health, selection and the final gate ask of a model (every such criterion, here):
STUCK_MOVE_M = 0.01  # a command that ends less than this from where it began went nowhere (stuck_streak)
IDLE_NEW_PX = 10  # ... and one that also sees fewer new pixels than this is idle (a turn back re-sees
# the rays' fringe, 4-5 px): with idle_is_no_movement its reward is the no-movement penalty
BARREN_NEW_PX = IDLE_NEW_PX  # a command that marks fewer new room pixels, moving or not, is barren (barren_streak)
BARREN_RUN_COMMANDS = 50  # a barren run this long is a loop, moving or not: tables count such episodes, the gate alarms
HEALTH_DEAD_MAX = 0.95  # a watched layer with at least this share of units never active is dead ...
HEALTH_SPREAD_MIN = 1e-4  # ... and so is a Q-map flatter than this (median over probes of max - min): not shipped
SELECT_MAX_STREAK = 20  # a validated model with a stuck run this long (commands that went nowhere) is not clean
GATE_MAX_STREAK = 10  # the gate: a shipped model's longest run of commands that went nowhere stays under this ...
GATE_PLATEAU_MAX = 0.01  # ... and its median share of valid actions tied at the Q-map's max at most this
# (and 0 failures). A stuck run or a plateau is the kit's fault and stops the run; a failure of a model that kept moving
# is the method's result (a SAM without a VFM may circle in explored rooms, as the paper says): reported.
BACKOFF_MAX_M = 0.05  # after a bump the robot reverses at most this far ...
BACKOFF_STEP_M = 0.005  # ... in checked steps of this, until it stands outside the configuration space
# Local pixels that command nothing: the robot would stop a radius short of them without moving and
# face them without turning (its centre and the pixels just ahead of it). The same state comes back.
LOCAL_NO_OP = ((np.hypot(LOCAL_FWD_M, LOCAL_RIGHT_M) < ROBOT_RADIUS_M + NO_MOVE_M)
               & (np.abs(np.degrees(np.arctan2(LOCAL_RIGHT_M, LOCAL_FWD_M))) < NO_TURN_DEG))


def valid_actions(overhead: np.ndarray, reachable: np.ndarray) -> np.ndarray:
    """Spatial actions allowed in a state: pixels not on a known obstacle, wall or target, that the planner can reach
    (one sealed off behind known obstacles leaves the robot where it is) and that command something (LOCAL_NO_OP)."""
    return (overhead != OBSTACLE) & (overhead != TARGET) & reachable & ~LOCAL_NO_OP


STEER_CHECK_M = 0.01  # a steering command's straight drive is checked against the known map every this far


def steering_free(maps: "Maps", xy: np.ndarray, yaw: float, directions: int, length_m: float) -> np.ndarray:
    """Steering headings whose straight drive of `length_m` stays out of the known configuration space (a drive into
    it bumps a known obstacle: -collision_penalty, and at a wall two such commands in turn were a loop)."""
    headings = yaw + 2 * np.pi * np.arange(directions) / directions
    checks = math.ceil(length_m / STEER_CHECK_M)
    along = np.arange(1, checks + 1) * (length_m / checks)  # metres ahead of each check
    pts = xy + along[None, :, None] * np.stack([np.cos(headings), np.sin(headings)], -1)[:, None, :]
    return ~maps.cspace[maps.to_px(pts)].any(axis=1)


def plan_command(maps: "Maps", xy: np.ndarray, yaw: float, action: int,
                 cfg: Config) -> tuple[list[np.ndarray], np.ndarray | None]:
    """The waypoints a command drives through (turning to face each first) and the point it turns to
    face when it has none: what VfmEnv executes, and what the idle mask predicts from."""
    if cfg.action == "steering":
        heading = yaw + 2 * math.pi * action / cfg.steering_directions
        return [xy + cfg.steering_step_m * np.array([math.cos(heading), math.sin(heading)])], None
    goal = spatial_goal(xy, yaw, action)
    path, short_by = maps.plan.path_to(goal)
    waypoints = truncate_path(xy, path, max(ROBOT_RADIUS_M - short_by, 0.0))
    return waypoints, (goal if not waypoints else None)


def step_reward(cfg: Config, motion: Motion, new_px: int, reseen_counts: np.ndarray, room_px: int,
                idle: bool = False) -> float:
    """Reward of one command (Section 3.3): its new pixels minus the revisit penalty of its re-seen ones;
    a collision or no movement (with idle_is_no_movement, an idle command too) gets -collision_penalty."""
    if motion.collided or motion.no_move or (cfg.idle_is_no_movement and idle):
        return -float(cfg.collision_penalty)
    return float(new_px) - revisit_penalty(cfg.penalty, reseen_counts, room_px, new_px)


def revisit_penalty(penalty: str, counts: np.ndarray, room_px: int, new_px: int = 0) -> float:
    """Penalty of one action from the updated visit counts f of its re-seen pixels (and its new ones):
    PENALTIES[penalty](f, room_px, new_px), or your function's where penalty names one (penalty_function)."""
    return (PENALTIES.get(penalty) or penalty_function(penalty))(counts.astype(np.float64), room_px, new_px)


# sigmoid: sum 2 / (1 + e^-f) (the paper's SAM-VFM-SIG). The incremental penalty in three readings:
# incremental-sum: sum f, the "pixel size of revisited areas" the text describes (it can "explode" past a
# collision's 15000); incremental: sum f / size(G), the printed formula (~1e-5 per pixel, zero in effect);
# incremental-mean: sum of f over all pixels seen in the action / their number (the authors' code; new pixels
# have f = 1; 0 when nothing was seen, where theirs was 0/0). none: 0.
PENALTIES.update({
    "sigmoid": lambda f, room, new: float(np.sum(2.0 / (1.0 + np.exp(-f)))),
    "incremental-sum": lambda f, room, new: float(f.sum()),
    "incremental": lambda f, room, new: float(f.sum() / max(room, 1)),
    "incremental-mean": lambda f, room, new: float((f.sum() + new) / (f.size + new)) if f.size + new else 0.0,
    "none": lambda f, room, new: 0.0,
})


# --- Your penalty (not the paper: --set penalty=path/to/file.py:NAME, "Code from files") ---
# NAME(f, room_px, new_px) -> float, as a PENALTIES entry: f, a float64 array, holds the visit counts of the pixels this
# command saw again (each counted once more for it, so >= 2); room_px is size(G), the pixels inside the walls; new_px
# the pixels it saw first. It returns the penalty, a finite number the reward subtracts from new_px. Each process
# loads it once (spawned workers, side-by-side stages and Ray tasks each import the file).

@functools.cache
def penalty_function(spec: str) -> Callable[[np.ndarray, int, int], float]:
    """Your revisit penalty, checked: an exception in it, or a value that is not a finite number, is one line."""
    fn = load_code(spec, "penalty")

    def checked(f: np.ndarray, room_px: int, new_px: int) -> float:
        try:
            value = fn(f, room_px, new_px)
        except Exception as exc:
            raise plugin_error(f"penalty {spec}", exc) from None
        try:  # (any real number: a numpy or torch scalar too)
            number = float(value) if not isinstance(value, (str, bytes)) else math.nan
        except (TypeError, ValueError):
            number = math.nan
        if not math.isfinite(number):
            raise PluginError(f"penalty {spec}: returned {value!r} for {f.size} re-seen px; expected a finite number")
        return number
    return checked


def truncate_path(start: np.ndarray, waypoints: list[np.ndarray], shorten_m: float) -> list[np.ndarray]:
    """The polyline start->waypoints with its last `shorten_m` metres cut off."""
    pts = [np.asarray(start, float)] + [np.asarray(w, float) for w in waypoints]
    seg = [float(np.hypot(*(b - a))) for a, b in zip(pts[:-1], pts[1:])]
    keep = sum(seg) - shorten_m
    if keep <= 0:
        return []
    out: list[np.ndarray] = []
    for a, b, length in zip(pts[:-1], pts[1:], seg):
        if keep <= length:
            if keep > 1e-9:
                out.append(a + (b - a) * (keep / length))
            break
        out.append(b)
        keep -= length
    return out


def spatial_goal(xy: np.ndarray, yaw: float, action: int) -> np.ndarray:
    """World point of a spatial action (a pixel of the heading-up local map)."""
    i, j = divmod(int(action), LOCAL_PX)
    return local_to_world(xy, yaw, LOCAL_FWD_M[i, j], LOCAL_RIGHT_M[i, j])


@dataclass
class Motion:
    """What executing one command did."""

    moved_m: float = 0.0
    turned_deg: float = 0.0
    collided: bool = False
    found: bool = False
    since_scan_m: float = 0.0  # travel since the last scan (scans are spaced across waypoints)
    since_scan_deg: float = 0.0  # turning since the last scan
    scanned_here: bool = False  # the latest pose has been scanned (skip a duplicate final scan)

    @property
    def no_move(self) -> bool:
        """No movement: it travelled under NO_MOVE_M and turned under NO_TURN_DEG."""
        return self.moved_m < NO_MOVE_M and abs(self.turned_deg) < NO_TURN_DEG


PE_MIN_DISTANCE_M = 1.0  # PE counts only episodes that travelled more than this (Section 4.2)

# One line of episodes.jsonl per episode, fields in file order: field -> (what its value must be, required when
# read, unit, what it is); `vfm.py schema` prints it. The authors' released file has no seed, train_seed, ce, pe,
# stuck_streak or barren_streak.
RECORD_SCHEMA: dict[str, tuple[str, bool, str, str]] = {
    "method": ("label", True, "-", "the config's label: the method's name, an ablation's or a plug-in agent's"),
    "seed": ("count", False, "-", "the room seed (9: the test set, 1: the validation set)"),
    "train_seed": ("count", False, "-", "the training run of a learned method's model (null: RAND, FRONTIER, agents)"),
    "episode": ("count", True, "-", "the room: room i of seed s depends on (s, i) alone"),
    "found": ("flag", True, "-", "a scan saw the target"),
    "failed": ("flag", True, "-", "the command budget was reached without seeing the target"),
    "commands": ("count", True, "commands", "commands executed"),
    "explored_px": ("count", True, "px", "room pixels seen at least once (128 px per m)"),
    "distance_m": ("amount", True, "m", "metres driven"),
    "grer": ("amount", True, "-", "sum over explored pixels of (visits - 1) / explored_px (lower is better)"),
    "ce": ("number", False, "px / command", "explored_px / commands"),
    "pe": ("number", False, "px / m", "explored_px / distance_m (null: 1 m or less)"),
    "stuck_streak": ("count", False, "commands",
                     f"the longest run of commands that each ended < {STUCK_MOVE_M * 100:g} cm from their start"),
    "barren_streak": ("count", False, "commands", f"the longest run of commands that each marked < {BARREN_NEW_PX} "
                      "new room pixels"),
    "mask_fallbacks": ("count", False, "commands", "commands where the idle mask left nothing and all valid stayed"),
    "shift": ("label", False, "-", "the shifted world it was played in (absent: the profile's own)"),
}
RECORD_FIELDS = tuple(RECORD_SCHEMA)


def efficiency(explored_px: int, commands: int, distance_m: float) -> tuple[float | None, float | None]:
    """CE (explored px per command) and PE (per metre; None unless the robot went over 1 m)."""
    return (float(explored_px / commands) if commands > 0 else None,
            float(explored_px / distance_m) if distance_m > PE_MIN_DISTANCE_M else None)


def episode_metrics(vfm_room: np.ndarray, commands: int, distance_m: float) -> dict[str, Any]:
    """Section 4.2 on the global VFM: explored px, GRER, CE, and PE (None where distance <= 1 m)."""
    counts = vfm_room[vfm_room > 0].astype(np.int64)
    explored = int(counts.size)
    ce, pe = efficiency(explored, commands, distance_m)
    return {"explored_px": explored, "grer": float((counts - 1).sum() / max(explored, 1)), "ce": ce, "pe": pe}


# --- Deviations 23: idle commands (mask_idle = false is the paper, which masks nothing of the kind) ---
# A command the plan says ends within STUCK_MOVE_M of its start and whose scans cannot reveal IDLE_NEW_PX new pixels
# changes nothing but the visit counts, so it is not an action. The bound is conservative: it never masks a command
# that can move or reveal. VfmEnv.action_mask leaves them out of the valid actions above with mask_idle (IdleMask).
IDLE_NEAR_M = ROBOT_RADIUS_M + STUCK_MOVE_M + 1.0 / PIXELS_PER_M  # farther goals always move the robot (a plan travels
# at least |goal| - max(radius, its shortfall), and a reachable goal's shortfall is < a radius + half a pixel diagonal)
SHORT_PLAN_SLACK_PX = math.sqrt(2) + 0.5  # a path from its cost: two half-diagonals (start, goal) and rounding
SHORT_PLAN_SLACK_M = 1e-7  # a planned travel from its straight line: the legs under 1e-9 m it drops, and rounding
LOCAL_GOAL_M = np.hypot(LOCAL_FWD_M, LOCAL_RIGHT_M)  # distance of each local pixel's centre from the robot
LOCAL_NEAR = LOCAL_GOAL_M < IDLE_NEAR_M
LOCAL_TURN_RAD = -np.arctan2(LOCAL_RIGHT_M, LOCAL_FWD_M)  # heading of each local pixel (left positive)


POSE_KEY_DIGITS = 9  # poses and plans equal to 1e-9 m (and rad) count as the same (IdleMask.seen_idle)


def plan_signature(waypoints: list[np.ndarray], face: np.ndarray | None) -> bytes:
    """A plan as bytes: two plans with the same signature drive the same motion."""
    pts = [*waypoints, *([face] if face is not None else [])]
    return np.round(np.array(pts, float).reshape(-1), POSE_KEY_DIGITS).tobytes() + (b"f" if face is not None else b"")


def planned_turns(xy: np.ndarray, yaw: float, waypoints: list[np.ndarray],
                  face: np.ndarray | None) -> tuple[float, list[tuple[float, float]]]:
    """Travel (m) and the turns (start, signed angle; radians relative to `yaw`) of a planned command."""
    travel, here, heading, turns = 0.0, np.asarray(xy, float), 0.0, []
    legs = [(w, True) for w in waypoints] + ([(face, False)] if face is not None else [])
    for p, drive in legs:
        d = p - here
        if np.hypot(*d) < 1e-9:
            continue
        delta = wrap_angle(math.atan2(d[1], d[0]) - yaw - heading)  # the signed turn, the shorter way
        turns.append((heading, delta))
        heading += delta
        if drive:
            travel += float(np.hypot(*d))
            here = p
    return travel, turns


HIT_SLACK_M = math.sqrt(0.5) / PIXELS_PER_M  # a hit pixel's centre lies within this of the point its ray marks
VIEW_RHO_STEP_M, VIEW_BETA_STEP_RAD = 0.0005, math.radians(0.1)  # radial and angular resolution of the view tables


def sector_distance(px: np.ndarray, py: np.ndarray, half: float, radius: float) -> np.ndarray:
    """Distance of points (px, py; apex at the origin, axis +x) to a circular sector of half-angle
    `half` (< 90 degrees) and `radius`: 0 inside."""
    r, ang = np.hypot(px, py), np.abs(np.arctan2(py, px))
    ex, ey = math.cos(half), math.sin(half)
    t = np.clip(px * ex + np.abs(py) * ey, 0.0, radius)
    return np.where(ang <= half, np.maximum(r - radius, 0.0), np.hypot(px - t * ex, np.abs(py) - t * ey))


@functools.lru_cache(maxsize=32)
def view_table(half: float, radius: float, margin_m: float) -> np.ndarray:
    """B[k]: the widest bearing off the heading (radians, seen from the robot's centre) of a point
    k * VIEW_RHO_STEP_M from the centre that lies within margin_m of the sensor's sector (apex on the
    front face), rounded up (to the wider neighbour row, plus an angular step); -1 where none does."""
    rho = np.arange(0.0, SENSOR_OFFSET_M + radius + margin_m + 3 * VIEW_RHO_STEP_M, VIEW_RHO_STEP_M)
    beta = np.arange(0.0, math.pi + VIEW_BETA_STEP_RAD, VIEW_BETA_STEP_RAD)
    px, py = rho[:, None] * np.cos(beta) - SENSOR_OFFSET_M, rho[:, None] * np.sin(beta)
    near = sector_distance(px, py, half, radius) <= margin_m + 1e-9
    b = np.where(near.any(axis=1), np.where(near, beta, -1.0).max(axis=1), -1.0)
    b = np.maximum(b, np.concatenate([b[1:], [-1.0]]))
    return np.where(b >= 0, np.minimum(b + VIEW_BETA_STEP_RAD, math.pi), -1.0)


def sensor_sectors(cfg: Config) -> tuple[tuple[float, float], tuple[float, float]]:
    """(half-angle, radius) of what one scan can mark: pixel centres its rays pass (integrate_scan's
    test), and the points its hits mark (pushed half a pixel into what they hit)."""
    fov = math.radians(cfg.sensor_fov_deg)
    return ((fov / 2 + fov / (cfg.sensor_rays - 1) / 2, cfg.sensor_range_m),
            (fov / 2, cfg.sensor_range_m + 0.5 / PIXELS_PER_M))


SHADOW_APEXES = 24  # sensor positions around the robot from which occlusion is judged (unseen_near)
SHADOW_BIN_RAD = math.radians(0.5)  # angular bins of the depth maps seen from them
SHADOW_SLACK_M = 1.0 / PIXELS_PER_M  # a pixel this far past the nearest known obstacle still counts as seen


def hidden_everywhere(points: np.ndarray, obstacles: np.ndarray, xy: np.ndarray, yaw: float) -> np.ndarray:
    """Points (P, 2) that known obstacle pixels (K, 2, centres; each blocking the rays within half a
    pixel diagonal of it) hide from the sensor at every heading the robot could turn to here: obstacle
    interiors and the shadows behind seen faces, which no scan from this spot can mark."""
    which = np.arange(len(points))  # the points hidden from every apex so far (few after the first)
    bins = int(round(2 * math.pi / SHADOW_BIN_RAD))
    for phi in yaw + 2 * math.pi * np.arange(SHADOW_APEXES) / SHADOW_APEXES:
        apex = xy + SENSOR_OFFSET_M * np.array([math.cos(phi), math.sin(phi)])
        q = obstacles - apex
        r = np.hypot(q[:, 0], q[:, 1])
        w, bearing = np.arcsin(np.minimum(HIT_SLACK_M / np.maximum(r, 1e-9), 1.0)), np.arctan2(q[:, 1], q[:, 0])
        lo = np.floor((bearing - w) / SHADOW_BIN_RAD).astype(np.int64)
        n = np.floor((bearing + w) / SHADOW_BIN_RAD).astype(np.int64) - lo + 1
        depth = np.full(bins, np.inf)
        idx = np.repeat(lo, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
        np.minimum.at(depth, idx % bins, np.repeat(r, n))
        p = points[which] - apex
        b = np.floor(np.arctan2(p[:, 1], p[:, 0]) / SHADOW_BIN_RAD).astype(np.int64) % bins
        which = which[np.hypot(p[:, 0], p[:, 1]) > depth[b] + SHADOW_SLACK_M]
        if not which.size:
            break
    return np.bincount(which, minlength=len(points)) > 0


@dataclass
class Unseen:
    """The room pixels never seen (visit count 0) near a pose: where they lie from the robot (bearing
    off its heading, distance), whether a hit on a known obstacle could mark them, and per pixel the
    half-width of the headings from which a scan here could mark it (`half`; -1: none)."""

    alpha: np.ndarray
    rho: np.ndarray
    by_hit: np.ndarray
    half: np.ndarray


def unseen_near(maps: "Maps", xy: np.ndarray, yaw: float, cfg: Config, moved: bool = False,
                scanned: tuple[float, ...] = ()) -> Unseen:
    """The Unseen pixels a command that stays within STUCK_MOVE_M of this pose could mark: turning on
    the spot here (moved=False), or from anywhere within STUCK_MOVE_M (moved=True, a looser bound); less those a
    scan from this spot at a heading in `scanned` had within reach (IdleMask.spots)."""
    (vis_half, vis_r), (hit_half, hit_r) = sensor_sectors(cfg)
    slack = STUCK_MOVE_M if moved else 0.0
    vis, hit = view_table(vis_half, vis_r, slack), view_table(hit_half, hit_r, HIT_SLACK_M + slack)
    reach_m = len(hit) * VIEW_RHO_STEP_M + STUCK_MOVE_M  # (a final scan from up to STUCK_MOVE_M on: reveal_bounds)
    reach = int(math.ceil(reach_m * PIXELS_PER_M)) + 2
    row, col = (int(v) for v in maps.to_px(xy))
    r0, c0 = max(row - reach, 0), max(col - reach, 0)
    win = (slice(r0, row + reach + 1), slice(c0, col + reach + 1))
    rows, cols = np.nonzero(maps.room[win] & (maps.vfm[win] == 0))
    solid = (maps.seg[win] == OBSTACLE) | (maps.seg[win] == TARGET)
    d = maps.to_world(rows + r0, cols + c0) - xy
    rho = np.hypot(d[:, 0], d[:, 1])
    k = (rho / VIEW_RHO_STEP_M).astype(np.int64)
    by_hit = dilate(solid, SQUARE_WIDTHS)[rows, cols]
    half = np.where(k < len(vis), vis[np.minimum(k, len(vis) - 1)], -1.0)
    half = np.where(by_hit & (k < len(hit)), np.maximum(half, hit[np.minimum(k, len(hit) - 1)]), half)
    keep = (half >= 0) | (rho <= reach_m)
    if scanned:  # (idle_spot_memory, after an idle turn here: rare, so the bearings of all only then)
        bearing = np.arctan2(d[:, 1], d[:, 0])
        for h in scanned:
            keep &= np.abs(wrap_angle(bearing - h)) > half
    orow, ocol = np.nonzero(solid)
    if orow.size and keep.any():
        keep[keep] = ~hidden_everywhere(d[keep] + xy, maps.to_world(orow + r0, ocol + c0), xy, yaw)
    return Unseen(wrap_angle(np.arctan2(d[keep, 1], d[keep, 0]) - yaw), rho[keep], by_hit[keep], half[keep])


def reveal_bounds(u: Unseen, deltas: np.ndarray, travels: np.ndarray, cfg: Config) -> np.ndarray:
    """For commands that turn on the spot by `deltas` (signed radians) and then drive `travels` (< STUCK_MOVE_M)
    straight on: how many Unseen pixels their scans could mark, at most. The turn's scans see what some heading it
    passes sees; the final scan, from up to `travel` further on, can add a crescent beyond the range (points a
    shifted sector holds that the unshifted one does not lie beyond its arc)."""
    inside, never = np.abs(u.alpha) <= u.half, u.half < 0  # (never: only a drive's final scan reaches them)
    first_left = np.where(inside, 0.0, np.where(never, np.inf, (u.alpha - u.half) % (2 * math.pi)))
    first_right = np.where(inside, 0.0, np.where(never, np.inf, (-u.alpha - u.half) % (2 * math.pi)))
    counts = np.where(deltas >= 0, np.searchsorted(np.sort(first_left), np.maximum(deltas, 0.0), side="right"),
                      np.searchsorted(np.sort(first_right), np.maximum(-deltas, 0.0), side="right"))
    (vis_half, vis_r), (hit_half, hit_r) = sensor_sectors(cfg)
    far = u.rho >= vis_r - SENSOR_OFFSET_M  # only they can lie beyond the arc of some heading's sector
    drive = np.flatnonzero((travels > 1e-9) & (counts < IDLE_NEW_PX))  # (the rest can reveal enough already)
    if drive.size and far.any():
        d, t = deltas[drive, None], travels[drive, None]
        unturned = np.where(d >= 0, first_left[far] > d, first_right[far] > -d)  # not seen on the turn
        b = u.alpha[far] - d
        px, py = u.rho[far] * np.cos(b) - SENSOR_OFFSET_M - t, u.rho[far] * np.sin(b)
        new = sector_distance(px, py, vis_half, vis_r) <= 1e-9
        by_hit = u.by_hit[far]  # (few: the hit sector's test runs on them alone)
        new[:, by_hit] |= sector_distance(px[:, by_hit], py[:, by_hit], hit_half, hit_r) <= HIT_SLACK_M
        counts[drive] += (unturned & new).sum(axis=1)
    return counts


class IdleMask:
    """The idle commands of one episode (Deviations 23) off the valid ones: those the plan says are idle
    (idle_pixels; a heading with no free drive, for steering), and those that were idle before from the very pose with
    the same plan (the world is fixed). If every valid action is idle, all are kept, and counted (fallbacks).
    With spot_memory (idle_spot_memory), the headings idle turns on the spot scanned from each spot (`spots`)."""

    def __init__(self, spot_memory: bool = False) -> None:
        self.seen: dict[tuple[float, float, float], dict[int, bytes]] = {}  # pose -> idle command -> its plan
        self.spots: dict[tuple[float, ...], set[float]] | None = {} if spot_memory else None  # spot -> headings
        self.fallbacks = 0

    def remember(self, pose: tuple[float, float, float], action: int, plan: tuple[list[np.ndarray], Any],
                 end: tuple[float, float, float]) -> None:
        """A command that turned out idle from this pose with this plan, and ended at `end`."""
        self.seen.setdefault(pose, {})[action] = plan_signature(*plan)
        if self.spots is not None and end[:2] == pose[:2]:  # a turn on the spot: a scan at each end
            self.spots.setdefault(pose[:2], set()).update((pose[2], end[2]))

    def scanned(self, xy: np.ndarray) -> tuple[float, ...]:
        """The headings (radians) idle turns scanned from this very spot."""
        return tuple(sorted(self.spots.get(pose_key(xy, 0.0)[:2], ()))) if self.spots else ()

    def seen_idle(self, maps: "Maps", xy: np.ndarray, yaw: float, allowed: np.ndarray, cfg: Config) -> np.ndarray:
        """Allowed commands that were idle before from this very pose with the same plan as now."""
        idle = np.zeros_like(allowed)
        for action, sig in self.seen.get(pose_key(xy, yaw), {}).items():
            if allowed[action] and plan_signature(*plan_command(maps, xy, yaw, action, cfg)) == sig:
                idle[action] = True
        return idle

    def filter(self, valid: np.ndarray, maps: "Maps", xy: np.ndarray, yaw: float, cfg: Config) -> np.ndarray:
        """The paper's valid actions less the idle ones: spatial pixels (flat), or steering headings whose drive is
        free; all kept where all are idle (counted in fallbacks; an empty steering mask lets the env try any one)."""
        if cfg.action != "steering":
            idle = idle_pixels(maps, xy, yaw, valid, cfg, self.scanned(xy))
            idle |= self.seen_idle(maps, xy, yaw, valid & ~idle, cfg)
            if idle.any() and not (valid & ~idle).any():
                self.fallbacks += 1
                return valid
            return valid & ~idle
        free = valid & ~self.seen_idle(maps, xy, yaw, valid, cfg)
        if free.any():
            return free
        # No full drive is free: keep the headings that can still move STUCK_MOVE_M (checked a step
        # beyond it) before the configuration space, and those whose turn could reveal enough.
        n = cfg.steering_directions
        turns = np.array([wrap_angle(2 * math.pi * a / n) for a in range(n)])
        keep = steering_free(maps, xy, yaw, n, STUCK_MOVE_M + STEER_CHECK_M)
        unseen = unseen_near(maps, xy, yaw, cfg, scanned=self.scanned(xy))
        keep |= reveal_bounds(unseen, turns, np.zeros(n), cfg) >= IDLE_NEW_PX
        keep &= ~self.seen_idle(maps, xy, yaw, keep, cfg)
        if not keep.any():
            self.fallbacks += 1
        return keep


def idle_pixels(maps: "Maps", xy: np.ndarray, yaw: float, valid: np.ndarray, cfg: Config,
                scanned: tuple[float, ...] = ()) -> np.ndarray:
    """Valid spatial actions (flat) the plan says are idle: they travel under STUCK_MOVE_M and no
    heading they pass can bring IDLE_NEW_PX never-seen room pixels into the sensor's reach (less those
    scanned from here: unseen_near)."""
    idle = np.zeros_like(valid)
    cand = np.flatnonzero(valid & LOCAL_NEAR.reshape(-1))
    if cand.size == 0:
        return idle
    # Goals the planner drives to straight: a turn to face them, then their distance less a radius.
    travel = np.maximum(LOCAL_GOAL_M.reshape(-1)[cand] - ROBOT_RADIUS_M, 0.0)
    turn = LOCAL_TURN_RAD.reshape(-1)[cand]
    goals = local_to_world(xy, yaw, LOCAL_FWD_M.reshape(-1)[cand], LOCAL_RIGHT_M.reshape(-1)[cand])
    around = np.flatnonzero(~maps.plan.lines_clear(goals))
    legs: dict[int, list[tuple[float, float]]] = {}  # plans of several turns (rare): the looser bound
    if around.size:
        travel[around], plans = maps.plan.short_plans(xy, yaw, goals[around], STUCK_MOVE_M)  # (farther: not idle)
        for k, leg in zip(around, plans):
            if len(leg) > 1 or (leg and leg[0][0] != 0.0):
                legs[int(k)] = leg
            else:
                turn[k] = leg[0][1] if leg else 0.0
    still = travel < STUCK_MOVE_M - 1e-6
    quiet, single = still.copy(), still.copy()
    single[list(legs)] = False
    if single.any():
        unseen = unseen_near(maps, xy, yaw, cfg, scanned=scanned)
        quiet[single] = reveal_bounds(unseen, turn[single], travel[single], cfg) < IDLE_NEW_PX
    if still[list(legs)].any():  # pixels within `half` of some heading their turns pass (ends included) come into view
        u = unseen_near(maps, xy, yaw, cfg, moved=True)
        for k, leg in legs.items():
            if still[k]:
                hit = np.abs(u.alpha) <= u.half
                for start, delta in leg:
                    hit |= np.abs(wrap_angle(u.alpha - (start + delta / 2))) - abs(delta) / 2 <= u.half
                quiet[k] = int(hit.sum()) < IDLE_NEW_PX
    idle[cand[quiet]] = True
    return idle


def pose_key(xy: np.ndarray, yaw: float) -> tuple[float, float, float]:
    """A pose to POSE_KEY_DIGITS, heading in [0, 2 pi) (a turn there and back lands within float rounding of it)."""
    return tuple(round(float(v), POSE_KEY_DIGITS) for v in (*xy, yaw % (2 * math.pi)))  # type: ignore[return-value]


# =====================================================================================
# environment
# =====================================================================================
# In: a config and an action per step. Out: VfmEnv, the paper's step (plan, drive, scan, reward, observe) as a gymnasium
# env (vfm/Explore-v0); each episode's record when it ends. Skip on a first read: Drive's contact and back-off details.

ENV_ID = "vfm/Explore-v0"  # gym.make(ENV_ID, method=..., config=..., overrides=..., render_mode=...)
RENDER_FPS = 8  # rgb_array frames per second (the GIFs show a frame for 120 ms)


class Drive:
    """One command's motion in an env's world: turn on the spot to face each waypoint, then drive to it, in checked
    increments, scanning on the way (env.scan); stops at a contact (backing off a bump) or when the target is seen."""

    def __init__(self, env: "VfmEnv"):
        self.env, self.world, self.maps, self.cfg = env, env.world, env.maps, env.cfg

    def __call__(self, waypoints: list[np.ndarray], face: np.ndarray | None) -> Motion:
        """Turn-then-drive along a command's waypoints, scanning on the way, stopping on contact."""
        m = Motion()
        for wp in waypoints:
            delta = wp - self.world.xy
            if np.hypot(*delta) < 1e-9:
                continue
            if not self._turn_to(math.atan2(delta[1], delta[0]), m) or not self._drive_to(wp, m):
                break
        else:
            if face is not None and np.hypot(*(d := face - self.world.xy)) > 1e-9:
                self._turn_to(math.atan2(d[1], d[0]), m)
        if not m.found and not m.scanned_here:
            m.found = self.env.scan()  # every action ends with a scan
        return m

    def _turn_to(self, target_yaw: float, m: Motion) -> bool:
        """Turn on the spot in checked increments; False when it collided or found the target."""
        xy, start = self.world.xy, self.world.yaw
        delta = wrap_angle(target_yaw - start)  # the shorter way, as the robot turns
        n = int(math.ceil(abs(math.degrees(delta)) / TURN_STEP_DEG))
        poses = [(xy, start + delta * k / n) for k in range(1, n + 1)]
        return self._advance(poses, math.degrees(abs(delta) / n) if n else 0.0, m, away=None)

    def _drive_to(self, goal: np.ndarray, m: Motion) -> bool:
        """Drive straight in checked increments; False when it collided or found the target."""
        start, yaw = self.world.xy.copy(), self.world.yaw
        length = float(np.hypot(*(goal - start)))
        n = max(int(math.ceil(length / MOVE_STEP_M)), 1)
        poses = [(start + (goal - start) * k / n, yaw) for k in range(1, n + 1)]
        return self._advance(poses, length / n, m, away=start - goal)

    def _advance(self, poses: list[tuple[np.ndarray, float]], step: float, m: Motion, away: np.ndarray | None) -> bool:
        """Move through poses, each `step` (degrees when turning, `away` None; metres when driving) past the last,
        checking every one for contact and scanning before the travel since the last scan exceeds its spacing. A bump
        while driving is perceived and backed off from (`away`). False when it collided or found the target."""
        turning = away is None
        for xy, yaw in poses:
            prev_xy, prev_yaw = self.world.xy.copy(), self.world.yaw
            self.world.set_pose(xy, yaw)
            if self.world.collides():
                touched = None if turning else self.world.contact_points()
                self.world.set_pose(prev_xy, prev_yaw)
                if touched is not None:
                    self.maps.mark_contact(touched)
                    self._back_off(away, m)
                m.collided = True
                return False
            m.scanned_here = False
            if turning:
                m.turned_deg, m.since_scan_deg = m.turned_deg + step, m.since_scan_deg + step
                due = m.since_scan_deg + step > self.cfg.scan_every_deg + 1e-9  # never exceed the spacing
            else:
                m.moved_m, m.since_scan_m = m.moved_m + step, m.since_scan_m + step
                due = m.since_scan_m + step > self.cfg.scan_every_m + 1e-9
            if due:
                m.since_scan_deg, m.scanned_here = 0.0, True
                m.since_scan_m = m.since_scan_m if turning else 0.0
                if self.env.scan():
                    m.found = True
                    return False
        return True

    def _back_off(self, away: np.ndarray, m: Motion) -> None:
        """After a bump, reverse (no turning) in checked steps until the robot stands outside the
        configuration space, so the next plan starts from a pose the planner accepts."""
        u, backed = away / max(float(np.hypot(*away)), 1e-12), 0.0
        while self.maps.blocked_at(self.world.xy) and backed < BACKOFF_MAX_M - 1e-9:
            prev = self.world.xy.copy()
            self.world.set_pose(prev + BACKOFF_STEP_M * u, self.world.yaw)
            if self.world.collides():
                self.world.set_pose(prev, self.world.yaw)
                return
            backed += BACKOFF_STEP_M
            m.moved_m += BACKOFF_STEP_M
            m.scanned_here = False


class VfmEnv(gym.Env):
    """Gymnasium env: reset(seed=S, options={'episode': i}) gives room i of seed S."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, cfg: Config | None = None, render_mode: str | None = None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise KitError(f"render_mode {render_mode!r}: this env renders 'rgb_array' only")
        self.render_mode = render_mode
        self._renderer: Any = None  # a Renderer of the current room, made on the first render()
        self.cfg = validate_config(cfg or Config())
        self.world, self.maps = World(self.cfg), Maps(self.cfg)
        top = float(np.iinfo(np.uint16).max)  # the largest value of any channel (a VFM count)
        self.observation_space = gym.spaces.Box(0.0, top, (self.cfg.channels, LOCAL_PX, LOCAL_PX), np.float32)
        self.action_space = gym.spaces.Discrete(self.cfg.n_actions)
        self.base_seed, self.episode = 0, -1
        self.room: Room | None = None
        self.on_scan: Callable[["VfmEnv"], None] | None = None  # called after every scan (rendering)
        self._reset_state()

    def _reset_state(self) -> None:
        self.commands, self.distance_m, self.found, self.done = 0, 0.0, False, False
        self.stuck_now = self.stuck_streak = 0  # consecutive commands so far that went nowhere, the longest such run
        self.barren_now = self.barren_streak = 0  # consecutive barren commands (BARREN_NEW_PX), the longest run
        self.idle = IdleMask(self.cfg.idle_spot_memory)
        self._mask: np.ndarray | None = None  # action_mask() of the current state
        self.state: LocalState | None = None
        self.trail: list[np.ndarray] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start room `options['episode']` (default: the next one) of the seed, or `options['room']`."""
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self.base_seed, self.episode = int(seed), -1
        self.episode = int(options["episode"]) if "episode" in options else self.episode + 1
        room = options.get("room")
        self.room = room if isinstance(room, Room) else sample_room(self.cfg, self.base_seed, self.episode)
        self.world.load(self.room)
        self.maps.reset()
        self._reset_state()
        self.trail.append(self.world.xy.copy())
        self.found = self.scan()
        self.maps.end_action()
        self.refresh()
        return self.observation(), {"episode": self.episode, "found": self.found}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Execute one command; reward per Section 3.3; terminated = target seen."""
        if self.done:
            raise RuntimeError("step() called on a finished episode; call reset()")
        if not self.action_space.contains(int(action)):
            raise ValueError(f"action {action!r} outside {self.action_space}")
        start_xy, pose = self.world.xy.copy(), pose_key(self.world.xy, self.world.yaw)
        plan = plan_command(self.maps, self.world.xy, self.world.yaw, int(action), self.cfg)
        motion = Drive(self)(*plan)
        new_px, reseen = self.maps.end_action()
        self.commands += 1
        went_nowhere = float(np.hypot(*(self.world.xy - start_xy))) < STUCK_MOVE_M
        self.stuck_now = self.stuck_now + 1 if went_nowhere else 0
        self.stuck_streak = max(self.stuck_streak, self.stuck_now)
        self.barren_now = self.barren_now + 1 if new_px < BARREN_NEW_PX else 0
        self.barren_streak = max(self.barren_streak, self.barren_now)
        self.distance_m += motion.moved_m
        self.found = self.found or motion.found
        # A turn on the spot that sees nothing new is as stuck as no movement (the corner loops of
        # the revisit penalties, Deviations 22), but only the paper's reward is the default.
        idle = went_nowhere and new_px < IDLE_NEW_PX
        if idle:  # the same plan from the same pose is idle again (the world is fixed; fewer pixels are new)
            self.idle.remember(pose, int(action), plan, pose_key(self.world.xy, self.world.yaw))
        reward = step_reward(self.cfg, motion, new_px, reseen, self.maps.room_px, idle)
        self.refresh()
        terminated, truncated = self.found, not self.found and self.commands >= self.cfg.command_budget
        self.done = terminated or truncated
        info: dict[str, Any] = {"new_px": new_px, "reseen_px": int(reseen.size), "collided": motion.collided,
                                "no_movement": motion.no_move, "idle": idle, "moved_m": motion.moved_m,
                                "found": self.found, "commands": self.commands}
        if self.done:
            info["episode_record"] = self.record()
        return self.observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """rgb_array: the GIFs' picture of the current state (room and path, VFM, state channels)."""
        if self.render_mode is None:
            return None
        if self.room is None:
            raise RuntimeError("render() before reset(): there is no room to draw yet")
        if self._renderer is None or self._renderer.room is not self.room:
            self._renderer = Renderer(self)
        return self._renderer.image()

    def close(self) -> None:
        """Release the PyBullet client."""
        self.world.close()

    def observation(self) -> np.ndarray:
        """The current state as the network sees it (C, 128, 128), decoded from the stored one."""
        s = self.state
        return decode_states(s.overhead, s.vfm if self.cfg.use_vfm else None, s.distance)

    def action_mask(self) -> np.ndarray:
        """Valid actions (read-only, computed once per state): reachable spatial pixels not on a known obstacle or wall,
        or steering commands that do not drive into one; with mask_idle, none the plan says is idle (IdleMask)."""
        if self._mask is None:
            xy, yaw, cfg, steering = self.world.xy, self.world.yaw, self.cfg, self.cfg.action == "steering"
            mask = (steering_free(self.maps, xy, yaw, cfg.steering_directions, cfg.steering_step_m) if steering
                    else valid_actions(self.state.overhead, self.state.reachable).reshape(-1))
            if cfg.mask_idle:  # Deviations 23 (the paper masks nothing more)
                mask = self.idle.filter(mask, self.maps, xy, yaw, cfg)
            if steering and not mask.any():
                mask = np.ones(cfg.steering_directions, bool)  # no heading drives free: any may be tried
            mask.setflags(write=False)
            self._mask = mask
        return self._mask

    @property
    def mask_fallbacks(self) -> int:
        """States of this episode where every valid action was idle (action_mask kept them all)."""
        return self.idle.fallbacks

    def refresh(self) -> None:
        """Where the robot now stands: plan from here, the local state, and a mask still to compute."""
        self.maps.plan_from(self.world.xy, goals=self.cfg.action == "spatial")
        self.state = self.maps.local_state(self.world.xy, self.world.yaw)
        self._mask = None

    def record(self) -> dict[str, Any]:
        """This episode's metrics so far, as one episodes.jsonl record."""
        m = episode_metrics(self.maps.vfm[self.maps.room], self.commands, self.distance_m)
        values = {"method": self.cfg.label, "seed": self.base_seed, "episode": self.episode, "commands": self.commands,
                  "train_seed": self.cfg.train_seed if self.cfg.policy == "learned" else None, "found": self.found,
                  "failed": not self.found, "distance_m": self.distance_m, "stuck_streak": self.stuck_streak,
                  "barren_streak": self.barren_streak, "mask_fallbacks": self.mask_fallbacks, **m}
        if self.cfg.shift != NO_SHIFT:  # records of the profile's own world stay as they were
            values["shift"] = self.cfg.shift
        return {k: values[k] for k in RECORD_FIELDS if k in values}

    def scan(self) -> bool:
        """One depth scan from the current pose into the maps; True when it saw the target."""
        dist, what, angles, origin = self.world.cast()
        self.maps.integrate_scan(dist, what, angles, origin, self.world.yaw)
        self.trail.append(self.world.xy.copy())
        if self.on_scan is not None:
            self.on_scan(self)
        return bool((what == HIT_TARGET).any())


def make_gym_env(method: str = "sam-vfm-sig", config: str | Path | None = None,
                 overrides: dict[str, Any] | None = None, render_mode: str | None = None) -> VfmEnv:
    """The entry point of gym.make(ENV_ID, ...): a method's preset, a TOML profile, overrides."""
    return VfmEnv(load_config(Path(config) if config is not None else None, method, overrides), render_mode)


if ENV_ID not in gym.registry:  # registered on import; a second import (e.g. as __main__) keeps the first
    # No TimeLimit: the env truncates at its own config's command_budget (with its episode record), which
    # overrides and shifted worlds change; a registered cap would cut a longer world short.
    gym.register(id=ENV_ID, entry_point=make_gym_env, max_episode_steps=None)


# =====================================================================================
# policies
# =====================================================================================
# In: the env and the episode's policy stream. Out: an action: RAND (uniform over valid actions),
# epsilon-greedy over a Q-network, the classical FRONTIER explorer, or a plug-in agent; PolicyFactory builds one per
# worker process. Skip on a first read: how FRONTIER picks and drops its goals, the plug-in agents.

Policy = Callable[[VfmEnv, np.random.Generator], int]  # (env, the episode's policy stream) -> action


def random_policy(env: VfmEnv, rng: np.random.Generator) -> int:
    """RAND (and the random phase of training): a uniformly random valid action (a reachable pixel of the
    local action map not on a known obstacle, or a free heading)."""
    valid = np.flatnonzero(env.action_mask())
    return int(rng.choice(valid)) if valid.size else int(rng.integers(env.cfg.n_actions))


class QPolicy:
    """Epsilon-greedy over a Q-network, restricted to valid actions; keeps the last Q-map."""

    def __init__(self, net: nn.Module, cfg: Config, device: torch.device, epsilon: float):
        self.net, self.cfg, self.device, self.epsilon = net, cfg, device, epsilon
        self.last_q: np.ndarray | None = None
        self.last_action: int | None = None

    def __call__(self, env: VfmEnv, rng: np.random.Generator) -> int:
        """Pick an action for the env's current state."""
        if rng.random() < self.epsilon:
            action = random_policy(env, rng)
            self.last_q = None
        else:
            q = q_values(self.net, env.observation()[None], self.cfg, self.device)[0]
            q = q.masked_fill(~torch.from_numpy(env.action_mask().copy()).to(q.device), -torch.inf)
            self.last_q = q.cpu().numpy()
            # argmax, exact ties broken uniformly from the episode's policy stream (a plain argmax sends a constant
            # Q-map to pixel 0, 0.5 m forward-left, every time)
            best = np.flatnonzero(self.last_q == self.last_q.max())
            action = int(best[0]) if best.size == 1 else int(rng.choice(best))
        self.last_action = action
        return action


FRONTIER_MIN_PX = 6  # smaller frontier clusters (sensor-gap specks) are not worth a trip
FRONTIER_MIN_GOAL_M = ROBOT_RADIUS_M + 0.03  # a closer frontier pixel is already under the robot's nose
FRONTIER_BLACKLIST_PX = 6  # radius around a goal that yielded nothing, dropped for the episode


class FrontierPolicy:
    """FRONTIER (Yamauchi 1997): go to the nearest frontier (known floor next to unknown room) by
    path distance on the configuration space, through the same local spatial action as SAM."""

    def __init__(self) -> None:
        self._episode: tuple[int, int] | None = None
        self.blocked: np.ndarray | None = None  # pixels dropped as goals this episode
        self._explored = -1  # explored pixels when the goal was picked
        self.goal: tuple[int, int] | None = None  # the frontier pixel aimed at (global row, col): the last trip's goal

    def frontier(self, maps: Maps) -> np.ndarray:
        """Frontier pixels worth visiting: floor with an unknown 4-neighbour inside the room."""
        near = ndimage.binary_dilation((maps.seg == UNKNOWN) & maps.room, ndimage.generate_binary_structure(2, 1))
        labels, _ = ndimage.label((maps.seg == FLOOR) & maps.room & near, structure=np.ones((3, 3), bool))
        keep = np.bincount(labels.ravel()) >= FRONTIER_MIN_PX
        keep[0] = False
        return keep[labels]

    def __call__(self, env: VfmEnv, rng: np.random.Generator) -> int:
        """The local spatial action that heads for the nearest frontier."""
        maps, key = env.maps, (env.base_seed, env.episode)
        if self._episode != key:
            self._episode, self.goal, self._explored = key, None, -1
            self.blocked = np.zeros_like(maps.room)
        explored = int(np.count_nonzero(maps.vfm))
        if self.goal is not None and explored <= self._explored:  # the last trip showed nothing new
            (r, c), (dr, dc) = self.goal, _disk_offsets(FRONTIER_BLACKLIST_PX)
            self.blocked[clamp(r + dr, 0, maps.n - 1), clamp(c + dc, 0, maps.n - 1)] = True
        self._explored = explored
        fr, fc = np.nonzero(self.frontier(maps) & ~self.blocked)
        far = np.hypot(*(maps.to_world(fr, fc) - env.world.xy).T) >= FRONTIER_MIN_GOAL_M
        found = self._nearest(env, fr[far], fc[far]) if far.any() else None
        if found is None:  # nothing left to explore that can be reached: wander
            self.goal = None
            return random_policy(env, rng)
        self.goal = found[0]
        # the action: the farthest point of the path that the local action map still holds
        d, cy, sy = found[1] - env.world.xy, math.cos(env.world.yaw), math.sin(env.world.yaw)
        fwd, right = d[..., 0] * cy + d[..., 1] * sy, d[..., 0] * sy - d[..., 1] * cy  # local_to_world's inverse
        i = LOCAL_CENTRE_PX - np.rint(fwd * PIXELS_PER_M).astype(int)
        j = LOCAL_CENTRE_PX + np.rint(right * PIXELS_PER_M).astype(int)
        inside = (i >= 0) & (i < LOCAL_PX) & (j >= 0) & (j < LOCAL_PX)
        k = len(inside) - 1 if inside.all() else max(int(np.argmin(inside)) - 1, 0)
        return int(i[k] * LOCAL_PX + j[k])

    @staticmethod
    def _nearest(env: VfmEnv, fr: np.ndarray, fc: np.ndarray) -> tuple[tuple[int, int], np.ndarray] | None:
        """The frontier pixel nearest by path on the configuration space (Dijkstra stops at the first
        one it reaches) and the path to it in world coordinates; None if none is reachable."""
        maps = env.maps
        r0, r1, c0, c1 = maps.room_span
        r0, c0 = r0 - 2, c0 - 2
        blocked, start = maps.passable(env.world.xy, r0, r1 + 2, c0, c1 + 2)
        ok = ~blocked[fr - r0, fc - c0]
        if not ok.any():
            return None
        ends = np.stack([fr[ok] - r0, fc[ok] - c0], axis=1)
        cost, via = plan_costs(np.where(blocked, np.inf, 1.0), *start, ends, True)
        reached = cost[ends[:, 0], ends[:, 1]]
        if not np.isfinite(reached).any():
            return None
        k = int(np.argmin(reached))
        path = plan_path(via, int(ends[k, 0]), int(ends[k, 1]))
        return (int(ends[k, 0] + r0), int(ends[k, 1] + c0)), maps.to_world(path[:, 0] + r0, path[:, 1] + c0)


# --- Plug-in agents (not the paper: anyone's explorer on the kit's rooms, `eval --agent SPEC`) ---
# SPEC is package.module:factory or path/to/file.py:factory. factory(cfg, device) returns an object with
# act(observation, action_mask) -> int, the observation and mask exactly as vfm/Explore-v0 gives them, and optionally
# reset(seed), called before every episode with a seed from that episode's policy stream (so a stochastic agent writes
# the same bytes with any --workers). The kit adds no epsilon; where no action is valid it acts as for RAND; an action
# outside the mask is refused. Each worker process builds its own agent from SPEC (on CUDA: one copy per worker).

class AgentPolicy:
    """A plug-in agent as a Policy: reset before each episode, act on the env's observation and mask, checked."""

    def __init__(self, spec: str, cfg: Config, device: torch.device):
        self.spec, factory = spec, load_code(spec, "--agent")
        try:
            self.agent = factory(cfg, device)
        except Exception as exc:
            raise plugin_error(f"agent {spec}", exc) from None
        if not callable(getattr(self.agent, "act", None)):
            raise KitError(f"--agent {spec}: the factory's object has no act(observation, action_mask)")

    def __call__(self, env: VfmEnv, rng: np.random.Generator) -> int:
        """The agent's action for the env's state (RAND's where no action is valid)."""
        try:
            if env.commands == 0 and callable(getattr(self.agent, "reset", None)):
                self.agent.reset(int(rng.integers(2 ** 63)))
            mask = env.action_mask()
            if not mask.any():
                return random_policy(env, rng)
            action = self.agent.act(env.observation(), mask.copy())
        except Exception as exc:
            raise plugin_error(f"agent {self.spec}", exc) from None
        try:  # (an int, or a numpy or torch integer scalar)
            index = -1 if isinstance(action, (bool, np.bool_)) else operator.index(action)
        except TypeError:
            index = -1
        if not 0 <= index < mask.size or not mask[index]:
            raise KitError(f"agent {self.spec}: room {env.episode}, command {env.commands + 1}: action {action!r} "
                           "is not a valid action (see action_mask)")
        return index


def policy_for(cfg: Config, checkpoint: Path | None = None, agent: str | None = None) -> Policy:
    """The acting policy: RAND, FRONTIER, a plug-in agent, or epsilon-greedy (eval_epsilon) over a checkpoint."""
    if (agent is None) == (cfg.policy == "agent"):
        raise KitError("policy 'agent' is a plug-in's: eval --agent SPEC --label NAME sets it, with no --checkpoint")
    if agent is not None:  # (agent_factory gives it no checkpoint; eval refuses one beside --agent)
        return AgentPolicy(agent, cfg, pick_device(cfg.device))
    if cfg.policy in ("random", "frontier"):
        if checkpoint is not None:
            raise KitError(f"--checkpoint is for learned methods; '{cfg.method}' takes none")
        return random_policy if cfg.policy == "random" else FrontierPolicy()
    if checkpoint is None:
        raise KitError(f"method '{cfg.method}' needs --checkpoint (a model.pt written by `vfm.py train`)")
    device = pick_device(cfg.device)
    return QPolicy(load_qnet(checkpoint, cfg, device), cfg, device, cfg.eval_epsilon)


@dataclass(frozen=True)
class PolicyFactory:
    """Builds a method's acting policy, in this process or in a worker: evaluation is handed this one
    object, so every process plays the policy of the model file that source.json names. Checked
    when made (a missing or mismatched model fails before anything is written)."""

    cfg: Config
    checkpoint: Path | None = None
    agent: str | None = None  # a plug-in agent's SPEC (each process imports it)

    def __post_init__(self) -> None:
        self()

    def __call__(self) -> Policy:
        return policy_for(self.cfg, self.checkpoint, self.agent)


# =====================================================================================
# network
# =====================================================================================
# In: decoded states (B, C, 128, 128). Out: the encoded input and Q-values from the ResNet-18
# Q-network (a 128 x 128 Q-map, or one value per heading), and checkpoints loaded without pickled
# code. Skip on a first read: bf16, thread and device helpers and the checkpoint-fit messages.

QNET_FORMAT = 1  # bump when the checkpoint layout changes


class BasicBlock(nn.Module):
    """ResNet basic block without batch norm or conv biases (stride 1 throughout)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.down = nn.Conv2d(c_in, c_out, 1, bias=False) if c_in != c_out else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """relu(conv(relu(conv(x))) + shortcut(x))."""
        y = self.conv2(F.relu(self.conv1(x), inplace=True))
        return F.relu(y + (x if self.down is None else self.down(x)), inplace=True)


class QNet(nn.Module):
    """ResNet-18 backbone (no BN, no conv biases; stem stride 2 + max-pool, stages stride 1) with
    a 1x1-conv head giving a 128x128 Q-map, or global pooling + linear for steering commands."""

    def __init__(self, in_channels: int, n_actions: int, width: int = 64, head_leak: float = 0.0, spatial: bool = True):
        super().__init__()
        w = width
        self.head_leak, self.spatial = head_leak, spatial  # the action space's kind picks the head, never its size
        if spatial and n_actions != LOCAL_PX * LOCAL_PX:
            raise ValueError(f"a spatial Q-map has {LOCAL_PX * LOCAL_PX} actions, not {n_actions}")
        self.stem = nn.Conv2d(in_channels, w, 7, stride=2, padding=3, bias=False)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        ws = [w, w, 2 * w, 4 * w, 8 * w]  # the stem's width, then each stage's (two blocks a stage)
        self.backbone = nn.Sequential(*[b for c, o in zip(ws, ws[1:]) for b in (BasicBlock(c, o), BasicBlock(o, o))])
        if self.spatial:
            self.head = nn.ModuleList([nn.Conv2d(c, o, 1) for c, o in ((8 * w, 2 * w), (2 * w, w // 2), (w // 2, 1))])
        else:
            self.fc = nn.Linear(8 * w, n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encoded states (B, C, P, P) from encode_states() -> Q-values (B, n_actions)."""
        x = self.backbone(self.pool(F.relu(self.stem(x), inplace=True)))
        # The head runs in fp32 even under bf16 autocast: bf16 Q-maps tie on hundreds of pixels.
        with torch.autocast(x.device.type, enabled=False):
            x = x.float()
            if not self.spatial:
                return self.fc(x.mean(dim=(2, 3)))
            for h in self.head[:2]:
                x = h(x)
                x = F.relu(x, inplace=True) if self.head_leak == 0.0 else F.leaky_relu(x, self.head_leak, inplace=True)
                x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = self.head[2](x)
            if x.shape[-1] != LOCAL_PX:
                x = F.interpolate(x, size=(LOCAL_PX, LOCAL_PX), mode="bilinear", align_corners=False)
            return x.flatten(1)


def build_qnet(cfg: Config) -> QNet:
    """The Q-network a config describes."""
    return QNet(cfg.channels, cfg.n_actions, cfg.net_width, cfg.head_leak, spatial=cfg.action == "spatial")


# What a checkpoint's meta says beside its method and training run (provenance: said, not matched): the
# network fields (FIELD_ROLES), the sizes after the two that give them, which must match; the saved order.
META_NETWORK = (*fields_of("network")[:2], "channels", "n_actions", *fields_of("network")[2:])


def net_meta(cfg: Config) -> dict[str, Any]:
    """What a checkpoint must match to be loaded into a config's network."""
    return {"kit": "vfm", "format": QNET_FORMAT, "method": cfg.method,
            **{k: getattr(cfg, k) for k in META_NETWORK}, "train_seed": cfg.train_seed}


def pick_device(name: str) -> torch.device:
    """cpu, cuda, or auto (cuda when there is one)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise KitError("--device cuda: no CUDA device is available here")
    return torch.device(name)


BF16_NATIVE_X86 = (("avx512_bw", "avx512_vl", "avx512_dq"), ("avx_ne_convert",))  # ATen's mkldnn bf16 check


def cpu_bf16_native(caps: dict[str, Any] | None = None) -> bool:
    """Whether torch runs bf16 convolutions natively on this CPU (oneDNN: AVX-512 BW/VL/DQ or AVX-NE-CONVERT on x86);
    without, it takes its slow reference path. Other architectures: True (not measured here, so no warning)."""
    caps = torch.cpu.get_capabilities() if caps is None else caps
    return (caps.get("architecture", "x86_64") != "x86_64"
            or any(all(caps.get(k) for k in need) for need in BF16_NATIVE_X86))


def slow_bf16_warning(cfgs: Iterable[Config], native: bool | None = None) -> str | None:
    """One warning line when a config computes in bf16 on a CPU without native bf16 (there torch's bf16
    convolutions are ~8x slower than fp32's: artifacts/README.md), else None."""
    on_cpu = [c for c in cfgs if c.precision == "bf16" and pick_device(c.device).type == "cpu"]
    if not on_cpu or (cpu_bf16_native() if native is None else native):
        return None
    return (f"warning: {on_cpu[0].label} computes in bf16, but this CPU has no native bf16 (AVX-512 BF16 / AMX): "
            f"torch's slow convolutions, ~8x fp32's time; --set precision=fp32 is faster (and makes other bytes)")


def autocast(cfg: Config, device: torch.device) -> contextlib.AbstractContextManager:
    """bf16 autocast when the config asks for it (weights stay fp32)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16")


def input_dtype(cfg: Config) -> torch.dtype:
    """The dtype the first convolution computes in: what autocast would cast its input to."""
    return torch.bfloat16 if cfg.precision == "bf16" else torch.float32


def encode_states(states: np.ndarray, cfg: Config, device: torch.device) -> torch.Tensor:
    """Decoded states (B, C, 128, 128) -> what the network eats (B, C, P, P), channels_last: visit
    counts as log(1 + f) (inputs stay O(1)), area-resized to net_input_px, cast to input_dtype().
    The replay stores this once per state; acting and the health check call it per batch."""
    x = torch.from_numpy(states).to(device).contiguous(memory_format=torch.channels_last)
    if cfg.use_vfm:
        x = torch.cat([x[:, :VFM_CHANNEL], x[:, VFM_CHANNEL:VFM_CHANNEL + 1].log1p(), x[:, VFM_CHANNEL + 1:]], dim=1)
    if cfg.net_input_px != LOCAL_PX:
        x = F.interpolate(x, size=(cfg.net_input_px, cfg.net_input_px), mode="area")
    return x.to(input_dtype(cfg))


EVAL_THREADS = 1  # torch threads of every action choice (eval workers, validation, render): batch-1 inference


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with n torch threads, then give back the caller's (a trainer's threads are its config's)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def available_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def load_checkpoint_file(path: Path) -> dict[str, Any]:
    """torch.load with weights_only=True (never runs pickled code); KitError when unreadable."""
    if not path.is_file():
        raise KitError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings(action="ignore"):  # (a refusal is one line: no library warning first)
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged or foreign file
        raise KitError(f"{path} is not a readable vfm checkpoint ({type(exc).__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("meta"), dict) or data["meta"].get("kit") != "vfm":
        raise KitError(f"{path} is not a vfm checkpoint")
    return data


def meta_mismatch(meta: dict[str, Any], cfg: Config) -> list[str]:
    """The fields of net_meta in which a checkpoint's network differs from the one a config builds."""
    want, made_with = net_meta(cfg), {"head_leak": 0.0}  # a field a checkpoint's meta lacks: the value it was made with
    return [k for k in META_NETWORK if meta.get(k, made_with.get(k)) != want[k]]


def check_meta(path: Path, meta: dict[str, Any], cfg: Config) -> None:
    """Refuse a checkpoint made for another method or network."""
    if diff := meta_mismatch(meta, cfg):
        have, need = (", ".join(f"{k}={d.get(k)!r}" for k in diff) for d in (meta, net_meta(cfg)))
        raise KitError(f"{path} holds a {meta.get('method')} network ({have}), "
                       f"not one for {cfg.method} with this config ({need}){profile_hint(meta)}")


def profile_hint(meta: dict[str, Any]) -> str:
    """'; pass --config P' for the profiles in configs/ that build the network a checkpoint holds (a
    profile whose base profile builds it too is left out: naming the base says it)."""
    fits = []
    for path in sorted(CONFIG_DIR.glob("*.toml")):
        with contextlib.suppress(KitError):
            if not meta_mismatch(meta, load_config(path, str(meta.get("method")))):
                fits.append(path.resolve())
    with_base = {p for p in fits if (base := profile_base(p)) is not None and base in fits}
    names = [str(p.relative_to(KIT_DIR)) if p.is_relative_to(KIT_DIR) else str(p) for p in fits if p not in with_base]
    return f"; pass --config {' or '.join(names)}" if names else ""


def model_profile(checkpoint: Path) -> Path | None:
    """The resolved config.toml a model was trained with, kept in its run folder (DIR/model.pt, DIR/checkpoint.pt,
    DIR/models/uNNNNNN.pt) or, for a shipped model (OUT/models/METHOD-tK.pt), in OUT/training/METHOD-tK/."""
    folder = checkpoint.parent
    places = [TrainingRun(folder).config]
    if folder.name == "models":
        places += [TrainingRun(folder.parent).config, Artifacts(folder.parent).training(checkpoint).config]
    return next((p for p in places if p.is_file()), None)


def load_qnet(path: Path, cfg: Config, device: torch.device) -> QNet:
    """A trained Q-network from model.pt or checkpoint.pt, checked against the config."""
    data = load_checkpoint_file(path)
    check_meta(path, data["meta"], cfg)
    net = build_qnet(cfg)
    try:
        net.load_state_dict(data["model"])
    except (KeyError, RuntimeError) as exc:
        raise KitError(f"{path}: weights do not fit the network ({str(exc).splitlines()[0]})") from None
    return net.to(device).to(memory_format=torch.channels_last).eval()


# =====================================================================================
# replay and training
# =====================================================================================
# In: a config and a run folder. Out: a trained run (checkpoints and their models, train.jsonl, TensorBoard), resumable
# bit for bit, by double DQN over a replay of encoded states, with health checks (Q spread, dead units, plateau share);
# then selection on seed 1 ships model.pt. Skip on a first read: the replay's layout, signals, the log's resume rules.

TRAIN_STREAM = 2  # random stream of the trainer's own choices (epsilon, replay sampling)
PROBE_STREAM = 3  # random stream of the health check's fixed probe states
HEALTH_PROBE_ROOMS, HEALTH_PROBE_STEPS = 8, 8  # probe states: 8 random-policy states in each of 8 training rooms

REPLAY_ARRAYS = ("inputs", "valid", "s", "s2", "action", "reward", "moved", "terminal")


class Replay:
    """Replay of what the network eats: each state is stored once, encoded (encode_states: resized, log-VFM, in the
    first conv's dtype, channels last) with its valid-action mask as bits; a transition points at two stored states.
    Sampling then only gathers. An episode of L commands stores L + 1 states: the ring starts with room for episodes of
    4+ commands on average and grows (rarely: shorter ones) before overwriting a state a held transition points at."""

    def __init__(self, capacity: int, cfg: Config):
        self.cfg, self.capacity = cfg, capacity
        self.n_states = capacity + capacity // 4 + 2  # room for each episode's extra first state
        # bf16 has no numpy dtype: its bits are kept as uint16 and viewed back when sampled
        px, store = cfg.net_input_px, (np.uint16 if input_dtype(cfg) == torch.bfloat16 else np.float32)
        self.inputs = np.zeros((self.n_states, px, px, cfg.channels), store)  # NHWC = channels_last
        self.valid = np.zeros((self.n_states, -(-cfg.n_actions // 8)), np.uint8)  # packed valid-action masks
        # s, s2: absolute state numbers of state and next state; moved: metres travelled (the discount's exponent)
        self.s, self.s2, self.action = (np.zeros(capacity, np.int64) for _ in range(3))
        self.reward, self.moved, self.terminal = (np.zeros(capacity, t) for t in (np.float32, np.float32, bool))
        self.states_written = self.written = 0

    def __len__(self) -> int:
        return min(self.written, self.capacity)

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays."""
        return sum(getattr(self, name).nbytes for name in REPLAY_ARRAYS)

    def add_state(self, observation: np.ndarray, mask: np.ndarray) -> int:
        """Store a decoded state (C, 128, 128) and its action mask; returns its absolute state number."""
        oldest = 0 if self.written < self.capacity else self.written % self.capacity  # the oldest transition's slot
        if self.written and self.states_written - self.n_states >= self.s[oldest]:  # its state would go: grow
            n = self.n_states + self.capacity // 4 + 1  # room for capacity // 4 + 1 more states
            held = np.arange(max(self.states_written - self.n_states, 0), self.states_written)
            for name in ("inputs", "valid"):  # every held state moves to its number's new slot
                old = getattr(self, name)
                new = np.zeros((n, *old.shape[1:]), old.dtype)
                new[held % n] = old[held % self.n_states]
                setattr(self, name, new)
            self.n_states = n
        k = self.states_written % self.n_states
        x = encode_states(observation[None], self.cfg, torch.device("cpu"))[0].permute(1, 2, 0)
        self.inputs[k] = (x.view(torch.int16) if x.dtype == torch.bfloat16 else x).numpy()
        self.valid[k] = np.packbits(mask)
        self.states_written += 1
        return self.states_written - 1

    def add(self, s: int, action: int, reward: float, moved_m: float, terminal: bool, s2: int) -> None:
        """Store a transition between two stored states."""
        k = self.written % self.capacity
        self.s[k], self.s2[k], self.action[k] = s, s2, action
        self.reward[k], self.moved[k], self.terminal[k] = reward, moved_m, terminal
        self.written += 1

    def sample(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """Slots of `batch` transitions, uniform over those held (add_state keeps every one's states)."""
        return rng.integers(0, len(self), batch)

    def states(self, numbers: np.ndarray, device: torch.device) -> torch.Tensor:
        """Encoded states (B, C, P, P), channels_last on the device, for absolute state numbers."""
        x = torch.from_numpy(self.inputs[numbers % self.n_states])
        return (x.view(torch.bfloat16) if self.inputs.dtype == np.uint16 else x).to(device).permute(0, 3, 1, 2)

    def masks(self, numbers: np.ndarray) -> np.ndarray:
        """Valid-action masks (B, n_actions) of stored states."""
        return np.unpackbits(self.valid[numbers % self.n_states], axis=1, count=self.cfg.n_actions).view(bool)

    def state_dict(self) -> dict[str, Any]:
        """Everything, as tensors and ints (loadable with weights_only=True)."""
        return ({"states_written": self.states_written, "written": self.written, "capacity": self.capacity}
                | {name: torch.from_numpy(getattr(self, name)) for name in REPLAY_ARRAYS})

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from state_dict()."""
        if d["capacity"] != self.capacity:
            raise KitError(f"replay capacity {d['capacity']} in the checkpoint, {self.capacity} in the config")
        self.states_written, self.written = int(d["states_written"]), int(d["written"])
        for name in REPLAY_ARRAYS:
            if getattr(self, name).shape != d[name].shape:  # a ring that grew
                setattr(self, name, np.empty(tuple(d[name].shape), getattr(self, name).dtype))
            getattr(self, name)[...] = d[name].numpy()
        self.n_states = len(self.inputs)
        oldest = 0 if self.written < self.capacity else self.written % self.capacity
        if self.written and self.s[oldest] < self.states_written - self.n_states:  # (saved before rings grew)
            raise KitError("the checkpoint's replay holds transitions whose states it no longer has; "
                           "train into a fresh folder")


def q_of_inputs(net: nn.Module, x: torch.Tensor, cfg: Config) -> torch.Tensor:
    """Q-values (B, n_actions) in fp32 for encoded states, without gradients."""
    with torch.no_grad(), autocast(cfg, x.device):
        return net(x).float()


def q_values(net: nn.Module, states: np.ndarray, cfg: Config, device: torch.device) -> torch.Tensor:
    """Q-values (B, n_actions) in fp32 for decoded states (B, C, 128, 128), without gradients."""
    return q_of_inputs(net, encode_states(states, cfg, device), cfg)


def step_discount(cfg: Config, moved_m: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """Each transition's discount (float32), 0 at terminals. Per distance (the authors' code) a turn
    on the spot travels 0 m and is not discounted at all, so a loop of turns has no finite value."""
    exponent = moved_m / cfg.gamma_distance_m if cfg.discount_by == "distance" else np.ones_like(moved_m)
    return (cfg.gamma ** exponent * ~np.asarray(terminal, bool)).astype(np.float32)


def double_dqn_targets(q2_online: torch.Tensor, q2_target: torch.Tensor, reward: torch.Tensor,
                       discount: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """r + discount * Q_target(s', argmax over valid a' of Q_online(s', a')); discount is 0 at terminals. Exact
    ties of the argmax are broken uniformly from torch's RNG (checkpointed)."""
    q2_online = q2_online if valid is None else q2_online.masked_fill(~valid, -torch.inf)
    tied = q2_online == q2_online.max(dim=1, keepdim=True).values
    if int(tied.sum(dim=1).max()) != 1:
        q2_online = torch.where(tied, torch.rand(q2_online.shape, device=q2_online.device), -1.0)
    return reward + discount * q2_target.gather(1, q2_online.argmax(dim=1, keepdim=True)).squeeze(1)


def fill_replay(cfg: Config, n: int, room_seed: int, policy_seed: int = 0) -> Replay:
    """A replay of n random-policy transitions (each state stored once), for benchmarks and tests."""
    replay, rng = Replay(n, cfg), np.random.default_rng(policy_seed)
    with contextlib.closing(VfmEnv(cfg)) as env:
        s = replay.add_state(env.reset(seed=room_seed)[0], env.action_mask())
        for _ in range(n):
            obs, r, term, trunc, info = env.step(a := random_policy(env, rng))
            s2 = replay.add_state(obs, env.action_mask())
            replay.add(s, a, r, info["moved_m"], term, s2)
            s = replay.add_state(env.reset()[0], env.action_mask()) if term or trunc else s2
    return replay


def training_env(cfg: Config) -> VfmEnv:
    """An env for training rooms: episodes cut at train_command_budget, not the evaluation budget."""
    return VfmEnv(dataclasses.replace(cfg, command_budget=cfg.train_command_budget))


def health_probes(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Fixed states the health check reads (decoded, with their action masks): random-policy states
    of the first training rooms, the same for every run of a config."""
    probes, rng = [], np.random.default_rng(np.random.SeedSequence([cfg.train_seed, PROBE_STREAM]))
    with contextlib.closing(training_env(cfg)) as env:
        for room in range(HEALTH_PROBE_ROOMS):
            env.reset(seed=cfg.train_seed, options={"episode": room})
            for _ in range(HEALTH_PROBE_STEPS):
                probes.append((env.observation(), env.action_mask()))
                if any(env.step(random_policy(env, rng))[2:4]):  # terminated or truncated
                    break
    return np.stack([state for state, _ in probes]), np.stack([mask for _, mask in probes])


def plateau_share(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per state, the share of the other valid actions tied exactly with the Q-map's max (greedy picks among them at
    random): 0 when one action holds the max, 1 when all valid ones do. Without the argmax the share means the same for
    18 headings as for 8000 pixels (with it, a steering network with no tie would get 1/18, over the gate's 0.01)."""
    masked = np.where(valid, q, np.nan)
    tied = (masked == np.nanmax(masked, axis=1, keepdims=True)).sum(axis=1)
    return (tied - 1) / np.maximum(valid.sum(axis=1) - 1, 1)


def network_health(net: "QNet", cfg: Config, device: torch.device,
                   probes: tuple[np.ndarray, np.ndarray]) -> dict[str, Any]:
    """Is the network alive? Spread of its Q-values over valid actions (median over the probe
    states) and the share of never-active ReLU units in each watched layer; `healthy` sums it up."""
    active: dict[str, torch.Tensor] = {}

    def hook(name: str, module: nn.Module, inputs: Any, output: torch.Tensor) -> None:
        active[name] = (output > 0).flatten(2).any(dim=2).any(dim=0)  # per channel, over batch and pixels

    # a layer with no unit ever active makes the Q-map constant (the head's hidden 1x1 convs; steering: pooled features)
    watched = {"head1": net.head[0], "head2": net.head[1]} if net.spatial else {"features": net.backbone}
    hooks = [m.register_forward_hook(functools.partial(hook, name)) for name, m in watched.items()]
    try:
        q = q_values(net, probes[0], cfg, device).cpu().numpy().astype(np.float64)
    finally:
        for h in hooks:
            h.remove()
    q = np.where(probes[1], q, np.nan)
    spread = float(np.median(np.nanmax(q, axis=1) - np.nanmin(q, axis=1)))
    plateau = float(np.median(plateau_share(q, probes[1])))
    dead = {f"dead_{name}": float(1.0 - a.float().mean()) for name, a in active.items()}
    healthy = math.isfinite(spread) and spread >= HEALTH_SPREAD_MIN and max(dead.values()) < HEALTH_DEAD_MAX
    return {"q_spread": spread, "q_mean": float(np.nanmean(q)), "plateau": plateau, **dead, "healthy": bool(healthy)}


class Learner:
    """Online and target Q-networks, SGD, and the double-DQN update."""

    def __init__(self, cfg: Config, device: torch.device):
        self.cfg, self.device = cfg, device
        self.net, self.target = (build_qnet(cfg).to(device).to(memory_format=torch.channels_last) for _ in range(2))
        self.target.requires_grad_(False).load_state_dict(self.net.state_dict())  # a frozen copy of the online network
        self.opt = torch.optim.SGD(self.net.parameters(), cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)

    def update(self, replay: Replay, idx: np.ndarray) -> tuple[float, float]:
        """One double-DQN step on replay slots: returns (Huber loss, max Q(s, a))."""
        cfg, dev = self.cfg, self.device
        s, s2 = replay.states(replay.s[idx], dev), replay.states(replay.s2[idx], dev)
        action = torch.from_numpy(replay.action[idx]).to(dev)
        reward = torch.from_numpy(replay.reward[idx] * cfg.reward_scale).to(dev)
        discount = torch.from_numpy(step_discount(cfg, replay.moved[idx], replay.terminal[idx])).to(dev)
        y = double_dqn_targets(q_of_inputs(self.net, s2, cfg), q_of_inputs(self.target, s2, cfg), reward, discount,
                               torch.from_numpy(replay.masks(replay.s2[idx])).to(dev))
        with autocast(cfg, dev):
            q = self.net(s)
        q_sa = q.float().gather(1, action[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(q_sa, y)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
        self.opt.step()
        return float(loss.detach()), float(q_sa.detach().max())


def epsilon_at(cfg: Config, step: int) -> float:
    """1 during the random phase, then linear from eps_start to eps_end over eps_steps steps."""
    if step < cfg.learning_starts:
        return 1.0
    frac = min((step - cfg.learning_starts) / cfg.eps_steps, 1.0)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


class Trainer:
    """The training run's whole state, so a checkpoint can resume it exactly."""

    def __init__(self, cfg: Config, out: Path, device: torch.device):
        self.cfg, self.out, self.run, self.device = cfg, out, TrainingRun(out), device
        torch.manual_seed(cfg.train_seed)
        self.learner, self.replay = Learner(cfg, device), Replay(cfg.replay_size, cfg)
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.train_seed, TRAIN_STREAM]))
        self.policy = QPolicy(self.learner.net, cfg, device, 1.0)
        self.env, self.probes = training_env(cfg), health_probes(cfg)
        self.step = self.updates = self.episode = 0  # environment steps taken, updates made, training rooms begun
        self.slot = self.last_good = -1  # the current state's replay number; the last checkpoint's update count

    def begin_episode(self) -> None:
        """Reset the env into the next training room and store its first state."""
        obs, _ = self.env.reset(seed=self.cfg.train_seed, options={"episode": self.episode})
        self.slot = self.replay.add_state(obs, self.env.action_mask())
        self.episode_actions, self.episode_reward, self.episode_losses, self.episode_q = [], 0.0, [], []

    def remember(self, obs: np.ndarray, action: int, reward: float, moved_m: float, terminated: bool) -> None:
        """Store the transition from the current state to the env's new one, `obs` (one environment step)."""
        nxt = self.replay.add_state(obs, self.env.action_mask())
        self.replay.add(self.slot, action, reward, moved_m, terminated, nxt)
        self.slot = nxt
        self.episode_actions.append(action)
        self.episode_reward += reward
        self.step += 1

    def learn(self) -> None:
        """One double-DQN update on a replay batch; a non-finite loss stops the run (KitError)."""
        loss, q_max = self.learner.update(self.replay, self.replay.sample(self.rng, self.cfg.batch_size))
        if not (math.isfinite(loss) and math.isfinite(q_max)):
            raise KitError(f"non-finite loss or Q-value at update {self.updates + 1} (loss {loss}, max Q {q_max}); "
                           f"the last good checkpoint (update {self.last_good}) is kept in {self.out}")
        self.updates += 1
        self.episode_losses.append(loss)
        self.episode_q.append(q_max)

    def end_episode(self, found: bool) -> dict[str, Any]:
        """The finished episode's log line; the next training room begins."""
        line = {"step": self.step, "episode": self.episode, "reward": self.episode_reward,
                "length": len(self.episode_actions), "found": bool(found),
                "loss": float(np.mean(self.episode_losses)) if self.episode_losses else None,
                "q_max": float(np.mean(self.episode_q)) if self.episode_q else None,
                "epsilon": self.policy.epsilon, "updates": self.updates}
        self.episode += 1
        self.begin_episode()
        return line

    def state_dict(self) -> dict[str, Any]:
        """The whole run: networks, optimizer, counters, RNGs, replay, the episode so far."""
        return {"meta": net_meta(self.cfg), "config": config_to_toml(self.cfg), "model": self.learner.net.state_dict(),
                "target": self.learner.target.state_dict(), "optimizer": self.learner.opt.state_dict(),
                "replay": self.replay.state_dict(), "step": self.step, "updates": self.updates, "episode": self.episode,
                "episode_actions": list(self.episode_actions), "episode_reward": self.episode_reward,
                "episode_losses": list(self.episode_losses), "episode_q": list(self.episode_q), "slot": self.slot,
                "rng": json.dumps(self.rng.bit_generator.state), "torch_rng": torch.get_rng_state()}

    def save(self) -> None:
        """Write models/uNNNNNN.pt (meta, weights, health: a candidate to ship) and checkpoint.pt
        (everything, to resume), each atomically."""
        state, health = self.state_dict(), network_health(self.learner.net, self.cfg, self.device, self.probes)
        atomic_torch_save({"meta": state["meta"], "model": state["model"], "updates": self.updates,
                           "health": health}, self.run.saved_model(self.updates))
        atomic_torch_save(state, self.run.checkpoint)
        self.last_good = self.updates

    def load(self, path: Path) -> None:
        """Resume from checkpoint.pt: restore everything and replay the current episode's actions."""
        data = load_checkpoint_file(path)
        check_meta(path, data["meta"], self.cfg)
        if data.get("config") != config_to_toml(self.cfg):
            raise KitError(f"{path} was trained with a different config; use another --out")
        try:
            for part, key in ((self.learner.net, "model"), (self.learner.target, "target"),
                              (self.learner.opt, "optimizer"), (self.replay, "replay")):
                part.load_state_dict(data[key])
            self.step, self.updates, self.episode = int(data["step"]), int(data["updates"]), int(data["episode"])
            self.rng.bit_generator.state = json.loads(data["rng"])
            torch.set_rng_state(data["torch_rng"])
            self.env.reset(seed=self.cfg.train_seed, options={"episode": self.episode})
            for a in data["episode_actions"]:  # the env is deterministic: replaying rebuilds its state
                self.env.step(int(a))
            self.episode_actions = [int(a) for a in data["episode_actions"]]
            self.episode_reward, self.slot = float(data["episode_reward"]), int(data["slot"])
            self.episode_losses, self.episode_q = ([float(v) for v in data[k]] for k in ("episode_losses", "episode_q"))
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise KitError(f"{path} is damaged or from another kit version ({type(exc).__name__})") from None
        self.last_good = self.updates


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save atomically (a crash never leaves a half-written checkpoint) through a file object: given a path, torch
    names the archive inside after the temp file (pid included), and the same weights would not give the same bytes."""
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        torch.save(obj, fh)


def drop_checkpoint(run: TrainingRun) -> None:
    """A finished run keeps what its artifacts need (model.pt, the validated models, the records)
    and gives up what only a resume needs: checkpoint.pt (the paper profile's is 2.1 GB, mostly the
    replay) and the saved models validation skipped (45 MB each there). run.finished says so first."""
    if not run.finished.exists():  # (else a drop that died half-way: finish it)
        validated = {json.loads(line)["model"] for line in run.validation.read_text().splitlines()}
        saved = [str(p.relative_to(run.root)) for p in sorted(run.models.glob("u*.pt"))]
        atomic_write_text(run.finished, json.dumps({
            "model_sha256": file_digest(run.model), "kept": sorted(validated),
            "dropped": [run.checkpoint.name] + [p for p in saved if p not in validated]}, indent=2) + "\n")
    for name in json.loads(run.finished.read_text())["dropped"]:
        (run.root / name).unlink(missing_ok=True)


def _open_run(cfg: Config, out: Path) -> tuple["Trainer", bool]:
    """A Trainer for a run directory: resumed from its checkpoint when there is one."""
    if cfg.policy != "learned":
        raise KitError(f"method '{cfg.method}' has nothing to train")
    device, run = pick_device(cfg.device), TrainingRun(out)
    run.claim(cfg)
    resumed = run.checkpoint.exists()
    if not resumed and run.finished.exists():
        raise KitError(f"{out} holds a finished run whose resume checkpoint was dropped ({run.finished}); "
                       f"its model is {run.model}; train into another --out")
    trainer = Trainer(cfg, out, device)
    trainer.load(run.checkpoint) if resumed else trainer.begin_episode()
    # lines written after the checkpoint (or by a run that died before its first one) would be repeated: drop them
    if run.log.exists():
        keep = []
        for line in run.log.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                if json.loads(line).get("step", 0) <= trainer.step:
                    keep.append(line)
        atomic_write_text(run.log, "".join(k + "\n" for k in keep))
    atomic_write_text(run.config, config_to_toml(cfg))
    return trainer, resumed


class TrainLog:
    """Where a training run reports: train.jsonl (episode and health lines), TensorBoard, a callback."""

    def __init__(self, trainer: "Trainer", on_log: Callable[[dict[str, Any]], None] | None):
        from torch.utils.tensorboard import SummaryWriter
        self.trainer, self.on_log = trainer, (lambda info: None) if on_log is None else on_log
        self.file = open(trainer.run.log, "ab", buffering=0)
        self.tb = SummaryWriter(str(trainer.run.tb), purge_step=trainer.step)
        self.window = (time.perf_counter(), trainer.step)  # steps/s over the last log interval
        self.first_update: tuple[float, int] | None = None  # (when, updates) at the first update this process made

    def write(self, line: dict[str, Any]) -> None:
        """One whole line (append_line: a crash or a full disk never leaves half of one)."""
        append_line(self.file, self.trainer.run.log, json.dumps(line))

    def after_step(self, episode_line: dict[str, Any] | None) -> None:
        """Log what this step finished: an episode, a health check, a Q-map image."""
        t, cfg, now = self.trainer, self.trainer.cfg, time.perf_counter()
        rate = (t.step - self.window[1]) / max(now - self.window[0], 1e-9)
        if t.updates and self.first_update is None:
            self.first_update = (now, t.updates)
        if episode_line is not None:
            self.write({**episode_line, "steps_per_s": rate})
            self.tb.add_scalar("episode/reward", episode_line["reward"], t.step)
            self.tb.add_scalar("episode/length", episode_line["length"], t.step)
        if t.step % cfg.log_every == 0:
            info = {"step": t.step, "updates": t.updates, "episode": t.episode, "epsilon": t.policy.epsilon,
                    "steps_per_s": rate, "loss": t.episode_losses[-1] if t.episode_losses else None,
                    "q_max": t.episode_q[-1] if t.episode_q else None}
            if self.first_update and t.updates > self.first_update[1]:  # the wall-clock still to go, at this pace
                (began, done), left = self.first_update, cfg.total_updates - t.updates
                info["projected_s"] = left * (now - began) / (t.updates - done)
            if t.updates:
                info["health"] = health = network_health(t.learner.net, cfg, t.device, t.probes)
                self.write({"kind": "health", "step": t.step, "updates": t.updates, **health})
                for k, v in health.items():
                    self.tb.add_scalar(f"health/{k}", float(v), t.step)
            for k in ("loss", "q_max", "epsilon", "steps_per_s"):
                if info[k] is not None:
                    self.tb.add_scalar(f"train/{k}", info[k], t.step)
            self.on_log(info)
            self.window = (now, t.step)
        if t.step % cfg.qmap_every == 0 and t.learner.net.spatial:
            q = q_values(t.learner.net, t.env.observation()[None], cfg, t.device)[0].reshape(1, LOCAL_PX, LOCAL_PX)
            self.tb.add_image("qmap", (q - q.min()) / (q.max() - q.min() + 1e-9), t.step)

    def close(self) -> None:
        self.file.close()
        self.tb.close()


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # Ctrl-C; docker stop, SLURM and Ray send SIGTERM


@contextlib.contextmanager
def signals_caught(caught: dict[str, int | None]) -> Iterator[None]:
    """For the block, SIGINT and SIGTERM only set caught["signal"], so that the training loop saves a
    checkpoint and stops between two steps; outside the main thread (no handlers there) nothing changes."""
    previous = {sig: signal.signal(sig, lambda signum, frame: caught.update(signal=signum)) for sig in STOP_SIGNALS
                if threading.current_thread() is threading.main_thread()}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def train(cfg: Config, out: Path, on_log: Callable[[dict[str, Any]], None] | None = None,
          stop: Callable[[int], bool] = lambda updates: False) -> dict[str, Any]:
    """Train a method into a run directory (resuming its checkpoint, if any); a finished run's model to ship is then the
    caller's to choose (select_model). The loop is the algorithm; the Trainer holds the run's state, TrainLog reports
    it. stop(updates), Ctrl-C or SIGTERM end the loop early with a checkpoint ("interrupted"; result["signal"] names the
    signal). Torch runs cfg.train_threads threads on any machine: the same seed gives the same bytes."""
    caught: dict[str, int | None] = {"signal": None}
    with hold_run_dir(out), torch_threads(cfg.train_threads), signals_caught(caught):
        result = _train_loop(cfg, out, on_log, lambda updates: caught["signal"] is not None or stop(updates))
    result["signal"] = caught["signal"] if result["status"] == "interrupted" else None
    return result


def _train_loop(cfg: Config, out: Path, on_log: Callable[[dict[str, Any]], None] | None,
                stop: Callable[[int], bool]) -> dict[str, Any]:
    """train()'s loop: until total_updates or stop(updates); a checkpoint at the end either way."""
    t, resumed = _open_run(cfg, out)
    log, status = TrainLog(t, on_log), "finished"
    try:
        while t.updates < cfg.total_updates:
            if stop(t.updates):
                status = "interrupted"
                break
            t.policy.epsilon = epsilon_at(cfg, t.step)
            action = t.policy(t.env, t.rng)  # act: epsilon-greedy over the online network
            obs, reward, terminated, truncated, info = t.env.step(action)
            t.remember(obs, action, reward, info["moved_m"], terminated)  # store (s, a, r, moved, done, s')
            if t.step > cfg.learning_starts:
                t.learn()  # learn: one double-DQN update per step once the random phase is over
            if t.step % cfg.target_update == 0:  # sync: the online weights into the target network
                t.learner.target.load_state_dict(t.learner.net.state_dict())
            log.after_step(t.end_episode(terminated) if terminated or truncated else None)
            if t.updates % cfg.checkpoint_every == 0 and t.updates not in (0, t.last_good):
                t.save()
        if t.updates != t.last_good:
            t.save()
    finally:
        log.close()
        t.env.close()
    return {"status": status, "step": t.step, "updates": t.updates, "episodes": t.episode, "resumed": resumed}


def choose_model(entries: list[dict[str, Any]], criterion: str) -> dict[str, Any] | None:
    """The validated model to ship: healthy ones only; None when there is none."""
    ok = [e for e in entries if e["healthy"]]
    if not ok:
        return None
    if criterion == "last":
        return max(ok, key=lambda e: e["updates"])
    # grer-clean: a model that loops in place for SELECT_MAX_STREAK commands is stuck, whatever its GRER;
    # grer-no-failures is the same with no streak limit. Among clean models only GRER counts.
    limit = SELECT_MAX_STREAK if criterion == "grer-clean" else math.inf

    def key(e: dict[str, Any]) -> tuple:
        loop = e.get("stuck_longest") or 0
        loop = loop if loop >= limit else 0
        return (e["failures"] > 0 or loop > 0, e["failures"], loop, e["grer"], -e["updates"])
    return min(ok, key=key)


def validate_saved_model(cfg: Config, out: Path, path: Path, workers: int) -> dict[str, Any]:
    """Health (from training) and seed-1 validation scores of one saved model of a run."""
    data, run = load_checkpoint_file(path), TrainingRun(out)
    entry = {"updates": int(data["updates"]), "model": str(path.relative_to(run.root)), **data["health"]}
    if entry["healthy"]:  # a dead network is not worth validating: it is never shipped
        records = evaluate([PolicyFactory(cfg, path)], cfg.select_seed, cfg.select_episodes,
                           run.validation_run(path), workers=workers)
        summary = summarize(records)
        entry.update(seed=cfg.select_seed, episodes=len(records), grer=summary["grer"]["mean"],
                     ce=summary["ce"]["mean"], pe_sum_over_n=summary["pe_sum_over_n"],
                     failures=summary["failures"], stuck_longest=summary["stuck"]["longest"])
    return entry


def select_model(cfg: Config, out: Path, workers: int = 1) -> dict[str, Any]:
    """Validate a finished run's saved models at every select_every updates and the last; copy the one
    select_criterion picks to out/model.pt. No healthy model: nothing is shipped (KitError)."""
    run = TrainingRun(out)
    with hold_run_dir(out), torch_threads(cfg.train_threads):  # (the run's threads, as in training)
        paths = sorted(run.models.glob("u*.pt"))
        due = [p for p in paths if int(p.stem[1:]) % cfg.select_every == 0 or int(p.stem[1:]) == cfg.total_updates]
        entries = [validate_saved_model(cfg, out, p, workers) for p in due]
        atomic_write_text(run.validation, "".join(json.dumps(e) + "\n" for e in entries))
        if (chosen := choose_model(entries, cfg.select_criterion)) is None:
            run.model.unlink(missing_ok=True)
            raise KitError(f"{out}: no healthy network among the validated models "
                           f"({', '.join(e['model'] for e in entries)}); nothing shipped (see {run.validation.name})")
        copy_atomic(run.root / chosen["model"], run.model)
        selected = {"criterion": cfg.select_criterion, **chosen}
        atomic_write_text(run.selected, json.dumps(selected, indent=2) + "\n")
    return selected


# =====================================================================================
# evaluation and tables
# =====================================================================================
# In: models (or RAND and FRONTIER) and seeded rooms. Out: episodes.jsonl (a whole, fsynced record per episode,
# resumable, the same bytes with any --workers), summaries, paired bootstrap comparisons (compare), the paper's four
# claims, Tables 4.1-4.4 and Figure 4.1. Skip on a first read: parse_records' record checks, the bootstrap's blocks.

def file_digest(path: Path) -> str:
    """sha256 of a file, hex."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def run_episode(env: VfmEnv, policy: Policy, seed: int, episode: int) -> dict[str, Any]:
    """Play room `episode` of `seed` to its end; the policy's randomness depends on (seed, episode)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, episode, POLICY_STREAM]))
    env.reset(seed=seed, options={"episode": episode})
    while True:
        _, _, terminated, truncated, info = env.step(policy(env, rng))
        if terminated or truncated:
            return info["episode_record"]


def parse_records(path: Path, repair_tail: bool = False) -> list[dict[str, Any]]:
    """Read an episodes.jsonl; a torn last line (a crash mid-write) is dropped when repair_tail."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise KitError(f"cannot read {path}: {exc.strerror}") from None
    *lines, tail = raw.split(b"\n")  # tail: the bytes after the last newline, empty for a whole file
    if tail.strip() and not repair_tail:
        lines.append(tail)
    elif tail.strip():
        with open(path, "r+b") as fh:  # drop the torn line so appends continue cleanly
            fh.truncate(len(raw) - len(tail))
    records, first_line = [], {}
    for no, text in enumerate(lines, 1):
        if not text.strip():
            continue
        try:
            rec = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise KitError(f"{path}:{no}: not a JSON line") from None
        if problem := ("expected a JSON object" if not isinstance(rec, dict) else _record_problem(rec)):
            raise KitError(f"{path}:{no}: {problem}")
        # the same room twice would count twice in every mean and narrow every interval
        key = (row_name(rec), rec.get("seed"), rec["episode"], rec.get("train_seed"))  # (a shifted world: its own row)
        if key in first_line:
            raise KitError(f"{path}:{no}: repeats line {first_line[key]} ({key[0]} seed "
                           f"{rec.get('seed')} episode {rec['episode']}); each room may be recorded once")
        first_line[key] = no
        records.append(complete_record(rec))
    return records


RECORD_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {  # what a value must be: test, words
    "label": (lambda v: isinstance(v, str), "a string"), "flag": (lambda v: isinstance(v, bool), "true or false"),
    "count": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "a whole number >= 0"),
    "amount": (lambda v: _finite_number(v) and v >= 0, "a finite number >= 0"),
    "number": (lambda v: _finite_number(v), "a finite number"),
}


def _record_problem(rec: dict[str, Any]) -> str | None:
    """Why a record cannot be used (RECORD_SCHEMA: a required field absent, a value of the wrong
    kind), or None. An optional field may be absent or null."""
    if missing := [k for k, (_, required, *_) in RECORD_SCHEMA.items() if required and k not in rec]:
        return f"missing field(s) {', '.join(missing)}"
    for key, (rule, required, *_) in RECORD_SCHEMA.items():
        if key in rec and (rec[key] is not None or required) and not RECORD_RULES[rule][0](rec[key]):
            return f"'{key}' must be {RECORD_RULES[rule][1]}" + ("" if required else " or null")
    return None


def complete_record(rec: dict[str, Any]) -> dict[str, Any]:
    """Fill in missing CE and PE from commands, explored_px and distance_m (the authors' released file has neither)."""
    ce, pe = efficiency(rec["explored_px"], rec["commands"], rec["distance_m"])
    return {**rec, "ce": rec.get("ce", ce), "pe": rec.get("pe", pe)}


def _stats(values: Any, missing: float | None = None) -> dict[str, float | int | None]:
    """Mean, population std (as the paper) and count; `missing` for both when there are no values."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return {"mean": missing, "std": missing, "n": 0}
    return {"mean": float(arr.mean()), "std": float(arr.std()), "n": int(arr.size)}


def count_failures(records: list[dict[str, Any]]) -> int:
    """Episodes that reached the command budget without seeing the target."""
    return sum(bool(r["failed"]) for r in records)


def longest(run: dict[str, int | None]) -> int:
    """A run metric's longest run, 0 where no episode recorded one (what the gate, shifts and scale tables print)."""
    return run["longest"] or 0


def run_summary(records: list[dict[str, Any]], key: str) -> dict[str, int | None]:
    """A run metric of the metric table (stuck, barren) over these episodes: the longest run any of them
    holds, and the episodes with one of at least run_of commands, among the n that record it (None: none)."""
    field, run_of = METRIC_TABLE[key].field, METRIC_TABLE[key].run_of
    have = [r[field] for r in records if r.get(field) is not None]
    return {"longest": max(have, default=None), "runs": sum(v >= run_of for v in have) if have else None,
            "n": len(have)}


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and (population) std of every metric; PE also as the paper's sum over valid / N."""
    n = len(records)
    pe_valid = [r["pe"] for r in records if r.get("pe") is not None]
    return {
        "method": records[0]["method"] if records else None,
        "seed": records[0].get("seed") if records else None,
        "train_seeds": sorted({r["train_seed"] for r in records if r.get("train_seed") is not None}),
        "episodes": n,
        "failures": count_failures(records),
        "grer": _stats([r["grer"] for r in records]),
        "ce": _stats([r["ce"] for r in records if r.get("ce") is not None]),
        "pe": _stats(pe_valid),
        "pe_sum_over_n": float(sum(pe_valid) / n) if n else None,
        "commands": _stats([r["commands"] for r in records]),
        "explored_px": _stats([r["explored_px"] for r in records]),
        "distance_m": _stats([r["distance_m"] for r in records]),
        **{key: run_summary(records, key) for key in RUN_KEYS},  # stuck, barren: {longest, runs, n}
    }


def model_factories(cfg: Config, checkpoints: list[Path]) -> list[PolicyFactory]:
    """A policy per model (evaluated under the training seed it records), or the one policy of RAND and FRONTIER."""
    if cfg.policy != "learned" or not checkpoints:  # (PolicyFactory names a missing or surplus model)
        return [PolicyFactory(cfg, checkpoints[0] if checkpoints else None)]
    seeds = [load_checkpoint_file(p)["meta"].get("train_seed", Config.train_seed) for p in checkpoints]
    if len(set(seeds)) < len(seeds):
        raise KitError(f"models of the same training seed given twice: {', '.join(map(str, checkpoints))}")
    # (a model saved before training seeds were recorded was trained with the default seed)
    return [PolicyFactory(dataclasses.replace(cfg, train_seed=int(k)), p) for k, p in zip(seeds, checkpoints)]


def expected_room(index: int, parts: int, episodes: int, first: int = 0) -> tuple[int, int]:
    """(model part, episode) the index-th record of a run directory must hold: parts in order, rooms
    first..first+episodes-1 each (one part: rooms first, first+1, ... without end, so a run can be extended)."""
    part, i = (0, index) if parts == 1 else divmod(index, episodes)
    return part, first + i


def model_source(f: "PolicyFactory") -> dict[str, Any]:
    """What source.json says of a policy: a model's training seed and file hash, or a plug-in agent's SPEC and the
    hash of the file defining its factory (a rerun with another file is refused)."""
    if f.agent is not None:
        return {"train_seed": None, "agent": f.agent, "sha256": code_digest(f.agent, "--agent")}
    if f.checkpoint is None:
        return dict.fromkeys(("train_seed", "checkpoint", "sha256"))
    return {"train_seed": f.cfg.train_seed, "checkpoint": str(f.checkpoint), "sha256": file_digest(f.checkpoint)}


def prepare_run_dir(out: Path, factories: list["PolicyFactory"], seed: int, episodes: int,
                    first: int = 0) -> list[dict[str, Any]]:
    """Create or resume a run directory for one method's models (one for RAND and FRONTIER, one per
    training seed for a learned method); refuse one that holds another method, seed, config or model."""
    cfg = factories[0].cfg  # (the models' configs differ in train_seed at most: records name each one's)
    run = EvalRun(out)
    run.claim(cfg)
    sources = [model_source(f) for f in factories]
    if run.source.exists():
        held = json.loads(run.source.read_text()).get("models", [{}])
        for was, now in zip(held, sources):
            if was.get("agent") is not None and was["agent"] == now.get("agent"):
                check_digest(code_file(now["agent"], "--agent")[0], was.get("sha256"), now["sha256"], run.source)
        if [m.get("sha256") for m in held] != [m["sha256"] for m in sources][:len(held)]:
            raise KitError(f"{out} holds episodes of other models ({run.source}); use another --out")
    records = parse_records(run.records, repair_tail=True) if run.records.exists() else []
    for no, rec in enumerate(records, 1):
        part, episode = expected_room(no - 1, len(factories), episodes, first)
        want = sources[part]["train_seed"] if part < len(factories) else "none"
        if (rec["method"], rec.get("seed"), rec.get("train_seed"), rec["episode"]) != (cfg.label, seed, want, episode):
            raise KitError(f"{run.records}:{no}: holds {rec['method']} seed {rec.get('seed')} train_seed "
                           f"{rec.get('train_seed')} episode {rec['episode']}, not {cfg.label} seed {seed} "
                           f"train_seed {want} episode {episode}; use another --out")
    atomic_write_text(run.config, config_to_toml(cfg))
    files = {k: {"file": getattr(cfg, k), "sha256": getattr(cfg, f"{k}_sha256")} for k, _ in recorded_files(cfg)}
    atomic_write_text(run.source, json.dumps({"models": sources, **files}, indent=2) + "\n")
    return records


_WORKER: dict[str, Any] = {}


def _worker_init(make_policy: "PolicyFactory") -> None:
    """Each worker process builds its own env and policy (and uses one torch thread)."""
    torch.set_num_threads(EVAL_THREADS)
    _WORKER["env"], _WORKER["policy"] = VfmEnv(make_policy.cfg), make_policy()


def _worker_episode(job: tuple[int, int]) -> dict[str, Any]:
    return run_episode(_WORKER["env"], _WORKER["policy"], *job)


def evaluate(factories: list["PolicyFactory"], seed: int, episodes: int, out: Path,
             on_episode: Callable[[dict[str, Any]], None] = lambda rec: None, workers: int = 1,
             on_start: Callable[[int], None] = lambda done: None, first: int = 0) -> list[dict[str, Any]]:
    """Evaluate rooms first..first+episodes-1 of `seed` for each model in turn into out/episodes.jsonl
    (one line per episode, flushed), resumable. With workers > 1 episodes run in parallel processes and
    are written in order: the same file. on_start(n): the records already there, before the first room."""
    with hold_run_dir(out):
        records = prepare_run_dir(out, factories, seed, episodes, first)
        on_start(len(records))
        for part, factory in enumerate(factories):
            have = sum(expected_room(i, len(factories), episodes)[0] == part for i in range(len(records)))
            if todo := [(seed, first + i) for i in range(have, episodes)]:
                _play_rooms(factory, todo, out, records, on_episode, workers)
        records = records[:episodes] if len(factories) == 1 else records
        atomic_write_text(EvalRun(out).summary, json.dumps(summarize(records), indent=2) + "\n")
    return records


def evaluate_agent(spec: str, cfg: Config, seed: int, episodes: int, out: Path, label: str, workers: int = 1,
                   first: int = 0) -> list[dict[str, Any]]:
    """A plug-in agent (SPEC; its contract above AgentPolicy) on rooms first..first+episodes-1 of `seed` in the method's
    world (cfg), recorded under `label` as a built-in method's episodes are: what `eval --agent SPEC --label` runs."""
    return evaluate([agent_factory(spec, cfg, label)], seed, episodes, out, workers=workers, first=first)


def agent_factory(spec: str, cfg: Config, label: str) -> "PolicyFactory":
    """A plug-in agent's PolicyFactory under its own label (one that names a built-in method is refused)."""
    if label in METHODS:
        raise KitError(f"--label {label}: names a built-in method; a plug-in agent needs a label of its own")
    return PolicyFactory(validate_config(dataclasses.replace(cfg, label=label, policy="agent")), None, spec)


def _play_rooms(make_policy: "PolicyFactory", todo: list[tuple[int, int]], out: Path, records: list[dict[str, Any]],
                on_episode: Callable[[dict[str, Any]], None], workers: int) -> None:
    """Play (seed, room) jobs with one model, appending each record to out/episodes.jsonl and `records`."""
    with contextlib.ExitStack() as stack:
        if workers > 1 and len(todo) > 1:
            pool = stack.enter_context(multiprocessing.get_context("spawn").Pool(
                min(workers, len(todo)), initializer=_worker_init, initargs=(make_policy,)))
            results: Iterator[dict[str, Any]] = pool.imap(_worker_episode, todo)
        else:
            stack.enter_context(torch_threads(EVAL_THREADS))  # the same numbers as in a worker
            env, policy = VfmEnv(make_policy.cfg), make_policy()
            stack.callback(env.close)
            results = (run_episode(env, policy, s, i) for s, i in todo)
        with open(path := EvalRun(out).records, "ab", buffering=0) as fh:
            for rec in results:
                append_line(fh, path, json.dumps(rec))
                records.append(rec)
                on_episode(rec)


PAPER_TABLES: dict[str, dict[str, Any]] = {  # the paper's Tables 4.1-4.4 (mean, std; failures of 200), beside ours
    "sam-vfm-sig": {"grer": (0.502, 0.452), "ce": (2906.379, 890.254), "pe": (6479.335, 2380.952), "failures": 0},
    "sam-vfm": {"grer": (0.839, 0.470), "ce": (1847.799, 377.058), "pe": (5402.662, 2076.554), "failures": 0},
    "sam": {"grer": (1.659, 1.738), "ce": (1882.847, 995.570), "pe": (4326.754, 2914.199), "failures": 2},
    "st-com": {"grer": (1.151, 1.421), "ce": (1437.152, 406.720), "pe": (5480.642, 2281.578), "failures": 4},
    "rand": {"grer": (3.420, 2.603), "ce": (834.312, 576.124), "pe": (3083.404, 1763.122), "failures": 7},
}
BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED = 10000, 0  # every interval is seeded: the same records give the same tables
BOOTSTRAP_BLOCK = 500  # resamples drawn at once (bounded memory)
IQM_TRIM = 0.25  # the interquartile mean drops the lowest and highest quarter (Agarwal et al. 2021)


@dataclass(frozen=True)
class Metric:
    """One row of the metric table: how a score is read from the records and how every table, claim
    and figure prints it."""

    field: str  # the record field it reads
    null_as: float  # an episode whose field is null (PE of one of 1 m or less): NaN leaves it out
    name: str  # short name: claims, axes, run tables
    title: str  # heading of its table (Table 4.x, shifted worlds)
    panel: str  # panel title in the shifted-world figure
    figure: str  # panel title in Figure 4.1
    digits: int  # decimals printed
    lower_is_better: bool
    paper_table: str | None = None  # the paper's table it is (its printed values sit beside ours)
    note: str = ""  # what Table 4.x adds to the title
    run_of: int | None = None  # a run length: printed as the longest, and the episodes with one of at least this


# A table row's metrics; PE both ways (Section 4.2): the paper's tables count an episode of 1 m or
# less as 0, its text leaves it out. A new metric is one row.
METRIC_TABLE: dict[str, Metric] = {
    "grer": Metric("grer", math.nan, "GRER", "GRER (lower is better)", "GRER (lower is better)",
                   "GRER (lower is better)", 3, True, "4.1"),
    "ce": Metric("ce", math.nan, "CE", "CE, explored px per command (higher is better)", "CE: px per command",
                 "CE (higher is better)", 1, False, "4.2"),
    "pe_tables": Metric("pe", 0.0, "PE", "PE, explored px per metre, as the paper's tables (higher is better)",
                        "PE: px per metre", "PE (higher is better)", 1, False, "4.3",
                        "PE, explored px per metre (higher is better), as the paper's tables compute it: sum over "
                        "episodes longer than 1 m / N (std counts the others as 0)"),
    "pe_text": Metric("pe", math.nan, "PE", "PE as the paper's text defines it: mean over episodes longer than 1 m",
                      "PE: px per metre, episodes > 1 m", "PE, episodes > 1 m (higher is better)", 1, False),
    "stuck": Metric("stuck_streak", math.nan, "stuck run",
                    f"commands in a row that each ended < {STUCK_MOVE_M * 100:g} cm from where it began",
                    "longest stuck run", "longest stuck run", 0, True, run_of=GATE_MAX_STREAK),
    "barren": Metric("barren_streak", math.nan, "barren run", f"commands in a row that marked < {BARREN_NEW_PX} new px",
                     "longest barren run", "longest barren run", 0, True, run_of=BARREN_RUN_COMMANDS),
}
TABLE_KEYS = tuple(k for k, m in METRIC_TABLE.items() if m.run_of is None)  # means, intervals, claims
RUN_KEYS = tuple(k for k, m in METRIC_TABLE.items() if m.run_of is not None)  # the longest and a count
HEADLINE_KEYS = ("grer", "ce", "pe_tables")  # what the claims, the shifted worlds and the scale study compare
FIGURE_KEYS = ("grer", "ce", "pe_text")  # Figure 4.1's panels


def by_training_run(records: list[dict[str, Any]]) -> dict[Any, list[dict[str, Any]]]:
    """A method's records per training seed, seeds in order (None, RAND's and FRONTIER's, last)."""
    runs: dict[Any, list[dict[str, Any]]] = {}
    for r in records:
        runs.setdefault(r.get("train_seed"), []).append(r)
    return {k: runs[k] for k in sorted(runs, key=lambda k: (k is None, k))}


def score_matrix(records: list[dict[str, Any]], key: str) -> tuple[np.ndarray, list[Any], list[int]]:
    """A metric as a (training runs, rooms) matrix, with the runs' training seeds and the rooms: one row for RAND and
    FRONTIER; a null value counts as the metric's null_as (PE: both ways, METRIC_TABLE)."""
    field, missing = METRIC_TABLE[key].field, METRIC_TABLE[key].null_as
    runs: dict[Any, dict[int, float]] = {}
    for k, rs in by_training_run(records).items():
        cells = runs[k] = {}
        for r in rs:  # (a dict would keep the last of a room played twice, silently)
            if r["episode"] in cells:
                run = "no training seed" if k is None else f"training seed {k}"
                raise KitError(f"{row_name(r)}: {run} plays room {r['episode']} twice")
            cells[r["episode"]] = missing if r[field] is None else r[field]
    seeds = list(runs)
    rooms = sorted(runs[seeds[0]])
    for k in seeds:
        if sorted(runs[k]) != rooms:
            raise KitError(f"{row_name(records[0])}: training seed {k} has other rooms than seed {seeds[0]} "
                           f"({len(runs[k])} vs {len(rooms)}); every run must play the same rooms")
    return np.array([[runs[k][e] for e in rooms] for k in seeds], float), seeds, rooms


def iqm(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean of the middle half of the values (NaNs are not allowed)."""
    from scipy.stats import trim_mean
    return trim_mean(values, IQM_TRIM, axis=axis)


def bootstrap(matrices: list[np.ndarray], stat: Callable[[np.ndarray], np.ndarray],
              resamples: int = BOOTSTRAP_RESAMPLES) -> np.ndarray:
    """(resamples, methods) bootstrap replicates of stat over (runs, rooms) matrices. Each replicate draws rooms with
    replacement, the same for every method (they played the same rooms: a paired design), and, independently per method,
    training runs with replacement: the interval covers the luck of both the rooms and the training runs."""
    rng, n_rooms = np.random.default_rng(BOOTSTRAP_SEED), matrices[0].shape[1]
    out = np.empty((resamples, len(matrices)))
    for b0 in range(0, resamples, BOOTSTRAP_BLOCK):
        b = min(BOOTSTRAP_BLOCK, resamples - b0)
        rooms = rng.integers(0, n_rooms, (b, 1, n_rooms))
        for j, m in enumerate(matrices):
            runs = rng.integers(0, m.shape[0], (b, m.shape[0], 1))
            out[b0:b0 + b, j] = stat(m[runs, rooms].reshape(b, -1))
    return out


def _interval(replicates: np.ndarray) -> tuple[float, float]:
    return tuple(map(float, np.percentile(replicates, [2.5, 97.5])))


def _nanmean(x: np.ndarray, axis: int | None = None) -> Any:
    """np.nanmean, an all-NaN slice NaN on purpose (PE where no episode is longer than 1 m), unwarned."""
    with warnings.catch_warnings(action="ignore", category=RuntimeWarning):
        return np.nanmean(x, axis=axis)


_nanmean_rows = functools.partial(_nanmean, axis=1)  # a bootstrap statistic: the mean of each replicate's row


def metric_summary(m: np.ndarray) -> dict[str, Any]:
    """Mean, population std (as the paper), IQM, each mean and IQM with its 95% bootstrap interval."""
    valid = m[~np.isnan(m)]
    row: dict[str, Any] = {**_stats(valid, math.nan), "runs": m.shape[0]}
    if valid.size == 0:
        return {**row, "low": math.nan, "high": math.nan, "iqm": math.nan,
                "iqm_low": math.nan, "iqm_high": math.nan}
    row["low"], row["high"] = _interval(bootstrap([m], _nanmean_rows)[:, 0])
    if np.isnan(m).any():  # an IQM over a varying number of episodes is not defined here
        row.update(iqm=math.nan, iqm_low=math.nan, iqm_high=math.nan)
    else:
        row["iqm"] = float(iqm(m.reshape(-1)))
        row["iqm_low"], row["iqm_high"] = _interval(bootstrap([m], iqm)[:, 0])
    return row


def method_table_row(records: list[dict[str, Any]]) -> dict[str, Any]:
    """One method's numbers for Tables 4.1-4.4 over all its training runs and rooms."""
    row: dict[str, Any] = {"n": len(records), "failures": count_failures(records)}
    for key in TABLE_KEYS:
        m, seeds, _ = score_matrix(records, key)
        row[key] = metric_summary(m)
    row["train_seeds"] = [k for k in seeds if k is not None]
    row.update({key: run_summary(records, key) for key in RUN_KEYS})
    return row


def compare(a: list[dict[str, Any]], b: list[dict[str, Any]], key: str) -> dict[str, Any]:
    """A paired comparison of two methods on the same rooms: the difference of their means (a - b)
    with its 95% bootstrap interval, the probability that a run of `a` beats a run of `b` in a room
    (Agarwal et al.'s probability of improvement), and a verdict on "a is better than b": holds
    (the interval lies on the better side of 0), does not hold (on the worse side), inconclusive."""
    names, seeds = f"{row_name(a[0])} and {row_name(b[0])}", sorted({r.get("seed") for r in a + b}, key=str)
    if len(seeds) > 1:  # rooms 0-99 of seed 1 and of seed 9 share their numbers, not their rooms
        raise KitError(f"{names}: records of room seeds {', '.join(map(str, seeds))}; a paired comparison is on one "
                       "seed's rooms")
    (ma, ka, rooms_a), (mb, kb, rooms_b) = score_matrix(a, key), score_matrix(b, key)
    if rooms_a != rooms_b:
        raise KitError(f"{names} played different rooms; a paired comparison needs the same")
    reps = bootstrap([ma, mb], _nanmean_rows)
    lo, hi = _interval(reps[:, 0] - reps[:, 1])
    sign = -1.0 if METRIC_TABLE[key].lower_is_better else 1.0
    x, y = sign * ma[:, None, :], sign * mb[None, :, :]  # higher is better now; (runs a, runs b, rooms)
    with np.errstate(invalid="ignore"):
        wins = np.where(np.isnan(x) | np.isnan(y), np.nan, (x > y) + 0.5 * (x == y))
    better_side, worse_side = (hi < 0, lo > 0) if sign < 0 else (lo > 0, hi < 0)
    diff, p_better = float(_nanmean(ma) - _nanmean(mb)), float(_nanmean(wins))  # (NaN: a side with no defined value)
    trained = trained_runs(ka, kb)
    return {"key": key, "diff": diff, "low": lo, "high": hi, "p_better": p_better,
            "verdict": "holds" if better_side else ("does not hold" if worse_side else "inconclusive"),
            "trained_runs": trained, **power(diff, lo, hi, trained or 1)}


Z_95, Z_80 = 1.959964, 0.841621  # a two-sided 5% test (z_0.975) with 80% power (z_0.8)


def power(diff: float, low: float, high: float, runs: int) -> dict[str, Any]:
    """What a paired interval can detect: the smallest difference a test at 5% would find 80% of the time (detectable),
    and the training runs per method at which a difference this size would be conclusive (runs_needed), both from the
    interval's half-width, assuming it shrinks as 1/sqrt(runs) (the rooms' share does not: an optimistic count)."""
    half = (high - low) / 2
    needed = math.ceil(runs * (half / abs(diff)) ** 2) if diff != 0 and math.isfinite(half / diff) else None
    return {"runs": runs, "detectable": (Z_95 + Z_80) / Z_95 * half, "runs_needed": needed}


ROOMS_ONLY = " (1 run: rooms only)"  # the mark of a verdict from one training run a method: an anecdote, not a claim
ROOMS_ONLY_NOTE = (f"{ROOMS_ONLY.strip()}: the verdict rests on one training run of a method, so its interval spans "
                   "rooms, not training runs: an anecdote until more runs land.")  # under a table that shows the mark


def trained_runs(*seeds: list[Any]) -> int | None:
    """The fewest training runs of the trained sides, given by their seeds (RAND, FRONTIER: [None]); else None."""
    return min((len(k) for k in seeds if k != [None]), default=None)


def rooms_only(c: dict[str, Any]) -> bool:
    """A comparison with one training run of a trained side: its interval spans rooms only (an anecdote, marked)."""
    return c["trained_runs"] == 1


def combine(verdicts: list[str]) -> str:
    """A claim made of several comparisons holds when all hold, fails when any fails."""
    return "does not hold" if "does not hold" in verdicts else "holds" if set(verdicts) <= {"holds"} else "inconclusive"


def row_name(rec: dict[str, Any]) -> str:
    """A record's table row: its method (label), plus its shifted world if any (two worlds never share a row)."""
    return rec["method"] if rec.get("shift") in (None, NO_SHIFT) else f"{rec['method']}@{rec['shift']}"


def load_runs(inputs: list[Path]) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Path]]:
    """Records per method from run directories or .jsonl files; a method may come from one input."""
    by_method: dict[str, list[dict[str, Any]]] = {}
    source: dict[str, tuple[int, Path]] = {}  # the input a method came from: its place, its file
    for n, item in enumerate(inputs):
        path = records_path(item)
        for rec in parse_records(path):
            if source.setdefault(method := row_name(rec), (n, path)) != (n, path):
                raise KitError(f"method '{method}' is in both {source[method][1]} and {path}")
            by_method.setdefault(method, []).append(rec)
    return by_method, {m: p for m, (_, p) in source.items()}


def records_path(item: Path) -> Path:
    """The episodes file of a run directory, or the .jsonl file itself; one that is not there is named."""
    path = EvalRun(item).records if item.is_dir() else item
    if not path.is_file():
        raise KitError(f"no episodes file at {path}")
    return path


def one_method_records(inputs: list[Path]) -> list[dict[str, Any]]:
    """One method's records gathered from several inputs (e.g. a run directory per training seed)."""
    recs = [r for item in inputs for r in parse_records(records_path(item))]
    names = sorted({row_name(r) for r in recs})
    if len(names) != 1:
        raise KitError(f"{' '.join(map(str, inputs))}: records of {len(names)} methods ({', '.join(names) or 'none'}); "
                       "one side of a comparison is one method")
    return recs


def _fmt(v: float, digits: int) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _comparison_line(a: str, b: str, c: dict[str, Any]) -> str:
    name, d = METRIC_TABLE[c["key"]].name, METRIC_TABLE[c["key"]].digits
    if math.isnan(c["diff"]):
        return f"{name}: {a.upper()} - {b.upper()} is undefined (a side with no defined value): inconclusive"
    line = (f"{name}: {a.upper()} - {b.upper()} = {c['diff']:+.{d}f} [{c['low']:+.{d}f}, {c['high']:+.{d}f}], "
            f"P({a.upper()} better) = {c['p_better']:.2f}: {c['verdict']}" + ROOMS_ONLY * rooms_only(c))
    if c["verdict"] != "inconclusive":
        return line
    need = "no number of runs" if c["runs_needed"] is None else f"~{c['runs_needed']} runs per method"
    runs = f"{c['runs']} run" + "s" * (c["runs"] != 1)
    return (line + f" (with {runs} it detects +-{c['detectable']:.{d}f} at 80% power; {need} would make "
            f"a difference this size conclusive)")


def paper_claims(by_method: dict[str, list[dict[str, Any]]]) -> list[tuple[str, str | None, list[str], bool]]:
    """The paper's four claims, each tested on the same rooms: (claim, verdict, the comparisons behind it, whether it
    rests on one training run of a method: rooms_only). verdict: holds, does not hold, inconclusive; None when a method
    it needs has no runs."""
    sig, others = "sam-vfm-sig", ("sam-vfm", "sam", "st-com")  # the paper's four, named: not the kit's list
    specs = [("SAM-VFM-SIG has the lowest GRER and the highest CE and PE of the four learned methods",
              [(sig, m, k) for k in HEADLINE_KEYS for m in others]),
             ("SAM-VFM and SAM-VFM-SIG have lower GRER than SAM", [(sig, "sam", "grer"), ("sam-vfm", "sam", "grer")]),
             ("every learned method beats RAND on GRER and CE",
              [(m, "rand", k) for m in (sig, *others) for k in ("grer", "ce")])]
    out: list[tuple[str, str | None, list[str], bool]] = []
    for text, pairs in specs:
        if missing := sorted({m for a, b, _ in pairs for m in (a, b) if m not in by_method}, key=METHODS.index):
            out.append((text, None, [f"not checked: no runs for {', '.join(m.upper() for m in missing)}"], False))
            continue
        done = [(a, b, compare(by_method[a], by_method[b], k)) for a, b, k in pairs]
        out.append((text, combine([c["verdict"] for _, _, c in done]), [_comparison_line(a, b, c) for a, b, c in done],
                    any(rooms_only(c) for _, _, c in done)))
    text = "SAM-VFM-SIG fails 0 of its episodes"
    if sig not in by_method:
        return out + [(text, None, ["not checked: no runs for SAM-VFM-SIG"], False)]
    recs, fails, runs = by_method[sig], count_failures(by_method[sig]), by_training_run(by_method[sig])
    each = ", ".join(f"t{k}: {count_failures(rs)}" for k, rs in runs.items() if k is not None)
    return out + [(text, "holds" if fails == 0 else "does not hold",
                   [f"{fails} of {len(recs)} episodes failed" + (f" ({each})" if each else "")],
                   trained_runs(list(runs)) == 1)]


def _ci(s: dict[str, Any], d: int, low: str = "low", high: str = "high") -> str:
    return f"[{_fmt(s[low], d)}, {_fmt(s[high], d)}]"


def md_table(header: list[str], rows: Iterable[Iterable[Any]]) -> list[str]:
    """A Markdown table's lines: the header, its rule, a line per row (every table of the kit)."""
    lines = ["| " + " | ".join(map(str, cells)) + " |" for cells in (header, *rows)]
    return [lines[0], "|" + "---|" * len(header), *lines[1:]]


def _run_cells(run: dict[str, int | None]) -> list[Any]:
    """A run row's two table cells: the longest run and the episodes with a long one ('-': not recorded)."""
    return ["-", "-"] if run["longest"] is None else [run["longest"], f"{run['runs']} / {run['n']}"]


def appendix_markdown(by_method: dict[str, list[dict[str, Any]]]) -> list[str]:
    """Every training run of every method on its own: means over its rooms."""
    runs = [METRIC_TABLE[k] for k in RUN_KEYS]
    header = ["method", "train seed", "N", "GRER", "CE", "PE (tables)", "failures",
              *(h for r in runs for h in (f"{r.name}: longest", f"{r.run_of} or more"))]
    rows = ([m.upper(), "-" if k is None else k, len(rs), _fmt(s["grer"]["mean"], 3), _fmt(s["ce"]["mean"], 1),
             _fmt(s["pe_sum_over_n"], 1), s["failures"], *(c for key in RUN_KEYS for c in _run_cells(s[key]))]
            for m, recs in by_method.items() for k, rs in by_training_run(recs).items() for s in [summarize(rs)])
    return md_table(header, rows) + [""]


def tables_markdown(rows: dict[str, dict[str, Any]], by_method: dict[str, list[dict[str, Any]]],
                    source: dict[str, Path]) -> str:
    """Tables 4.1-4.4 as Markdown, ours beside the paper's, then the claims and every run."""
    out = ["# Tables 4.1-4.4", "",
           "Ours, over every training run and room of a method: mean, population std (as the paper), interquartile "
           f"mean (IQM), each with a 95% bootstrap interval ({BOOTSTRAP_RESAMPLES} resamples of rooms and of "
           f"training runs, seed {BOOTSTRAP_SEED}). Paper: the printed values.", ""]
    for key, metric in ((k, m) for k, m in METRIC_TABLE.items() if m.paper_table):
        d = metric.digits
        paper = {m: PAPER_TABLES.get(m, {}).get(metric.field) or (None, None) for m in rows}
        out += [f"## Table {metric.paper_table}: {metric.note or metric.title}", "", *md_table(
            ["method", "runs", "N", "mean", "std", "95% CI", "IQM", "IQM 95% CI", "paper mean", "paper std"],
            ([m.upper(), s["runs"], s["n"], _fmt(s["mean"], d), _fmt(s["std"], d), _ci(s, d), _fmt(s["iqm"], d),
              _ci(s, d, "iqm_low", "iqm_high"), _fmt(paper[m][0], d), _fmt(paper[m][1], d)]
             for m, s in ((m, row[key]) for m, row in rows.items()))), ""]
    out += [f"## Table 4.3b: {METRIC_TABLE['pe_text'].title}", "", *md_table(
        ["method", "episodes > 1 m", "mean", "std", "95% CI"],
        ([m.upper(), f"{s['n']} of {row['n']}", _fmt(s["mean"], 1), _fmt(s["std"], 1), _ci(s, 1)]
         for m, row in rows.items() for s in [row["pe_text"]]))]
    runs = [METRIC_TABLE[k] for k in RUN_KEYS]
    paper_f = {m: PAPER_TABLES.get(m, {}).get("failures") for m in rows}
    out += ["", "## Table 4.4: failures (command budget reached)", "", *md_table(
        ["method", "failures", "paper",
         *(h for r in runs for h in (f"longest {r.name}", f"episodes with one of {r.run_of}+"))],
        ([m.upper(), f"{row['failures']} / {row['n']}", "-" if paper_f[m] is None else f"{paper_f[m]} / 200",
          *(c for k in RUN_KEYS for c in _run_cells(row[k]))] for m, row in rows.items()))]
    out += [""] + [f"A {r.name}: {r.title} (- where not recorded)." for r in runs]
    out += ["", "## Appendix: every training run", "", *appendix_markdown(by_method),
            "## The paper's claims, tested on the same rooms", "",
            "Each comparison: the difference of the means with its 95% paired bootstrap interval and the "
            "probability that a training run of the first method beats one of the second in a room. A claim "
            "holds when every interval lies on its side of 0, does not hold when one lies on the other side, "
            "and is inconclusive otherwise.", ""]
    for i, (claim, verdict, lines, one_run) in enumerate(claims := paper_claims(by_method), 1):
        out.append(f"{i}. {claim}: **{verdict}**" + ROOMS_ONLY * one_run if verdict else f"{i}. {claim}: {lines[0]}")
        out += [f"   - {line}" for line in (lines if verdict else [])]
    out += ["", ROOMS_ONLY_NOTE] * any(one_run for *_, one_run in claims)
    out += ["", "Sources: " + ", ".join(f"{m}: `{p}`" for m, p in source.items()), ""]
    return "\n".join(out)


def tables_csv(rows: dict[str, dict[str, Any]]) -> str:
    """One CSV row per method and metric."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "metric", "runs", "n", "mean", "std", "low", "high", "iqm", "iqm_low", "iqm_high",
                "paper_mean", "paper_std"])
    for m, row in rows.items():
        for key in TABLE_KEYS:
            s = row[key]
            paper = PAPER_TABLES.get(m, {}).get(METRIC_TABLE[key].field) if METRIC_TABLE[key].paper_table else None
            w.writerow([m, key, s["runs"], s["n"], s["mean"], s["std"], s["low"], s["high"], s["iqm"],
                        s["iqm_low"], s["iqm_high"], paper[0] if paper else "", paper[1] if paper else ""])
        paper_f = PAPER_TABLES.get(m, {}).get("failures")
        w.writerow([m, "failures", row["grer"]["runs"], row["n"], row["failures"], "", "", "", "", "", "",
                    "" if paper_f is None else paper_f, ""])
        for key in RUN_KEYS:  # (mean: the longest run, then the episodes with a long one; n: those recording it)
            run = row[key]
            w.writerow([m, f"{key}_longest", row["grer"]["runs"], run["n"], run["longest"], "", "", "", "", "",
                        "", "", ""])
            w.writerow([m, f"{key}_{METRIC_TABLE[key].run_of}_or_more", row["grer"]["runs"], run["n"],
                        run["runs"], "", "", "", "", "", "", "", ""])
    return buf.getvalue()


def save_figure(fig: Any, out: Path) -> None:
    """Save a matplotlib figure as PNG via a temp file and rename, then close it."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    try:
        with atomic_output(out) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)


def subplots(*args: Any, **kwargs: Any) -> tuple[Any, Any]:
    """plt.subplots on matplotlib's off-screen Agg backend (every figure of the kit is a file)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(*args, **kwargs)


def plot_figure_4_1(by_method: dict[str, list[dict[str, Any]]], out: Path) -> None:
    """Figure 4.1: each method's per-episode GRER, CE and PE sorted low to high; over several
    training runs the line is their mean at each rank and the band spans the runs."""
    fig, axes = subplots(1, 3, figsize=(15, 4.2))
    share = np.linspace(0.0, 1.0, 201)
    for m, recs in by_method.items():
        for ax, key in zip(axes, FIGURE_KEYS):
            mat, _, _ = score_matrix(recs, key)
            curves = np.array([np.quantile(row[~np.isnan(row)], share) for row in mat if (~np.isnan(row)).any()])
            if not len(curves):
                continue
            runs = f" ({len(curves)} runs)" if len(curves) > 1 else ""
            line, = ax.plot(share, curves.mean(axis=0), label=m.upper() + runs, lw=1.5)
            if len(curves) > 1:
                ax.fill_between(share, curves.min(axis=0), curves.max(axis=0), color=line.get_color(), alpha=0.2)
    for ax, metric in zip(axes, (METRIC_TABLE[key] for key in FIGURE_KEYS)):
        ax.set(title=metric.figure, xlabel="share of episodes (sorted by score)", ylabel=metric.name)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("Figure 4.1: per-episode scores, each method sorted low to high; bands: lowest to highest "
                 "training run (positions are not comparable across methods)")
    save_figure(fig, out)


def write_tables(inputs: list[Path], out: Path) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """tables.md, tables.csv and figure-4-1.png from episode files; returns rows and missing methods."""
    by_method, source = load_runs(inputs)
    if not by_method:  # (refused before anything is written)
        raise KitError("no episodes in the given runs")
    order = [m for m in METHODS if m in by_method] + sorted(set(by_method) - set(METHODS))
    by_method = {m: by_method[m] for m in order}
    rows = {m: method_table_row(recs) for m, recs in by_method.items()}
    make_dir(out)
    files = Artifacts(out)
    atomic_write_text(files.tables, tables_markdown(rows, by_method, {m: source[m] for m in order}))
    atomic_write_text(files.tables_csv, tables_csv(rows))
    plot_figure_4_1(by_method, files.figure)
    return rows, [m for m in METHODS if m not in by_method]


# =====================================================================================
# rendering
# =====================================================================================
# In: a policy and a room, or training logs. Out: an off-screen GIF of an episode (the room with its explored area
# and path, the VFM, the state channels, the Q-map) and training-curve PNGs. Skip on a first read: all of it.

PANEL_PX, CHANNEL_PX, HEADER_PX = 320, 160, 16  # in a GIF frame: the side of a top-down panel, of a state channel
GIF_HOLD_FRAMES = 8  # frames' worth of time the last frame of an episode stays on screen
TRUTH_COLORS = np.array([[245] * 3, [70] * 3, [20] * 3, [220, 40, 40]], np.uint8)  # floor, obstacle, wall, target
EXPLORED_TINT = np.array([150, 200, 255], np.uint8)
SEG_COLORS = np.array([[0, 0, 0], [235, 235, 235], [110, 110, 110], [220, 40, 40], [30, 90, 230]], np.uint8)


def _colormap(values: np.ndarray, name: str, vmax: float) -> np.ndarray:
    from matplotlib import colormaps
    lut = (colormaps[name](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    return lut[np.clip(values / max(vmax, 1e-9) * 255, 0, 255).astype(np.uint8)]


def _resize(img: np.ndarray, size: int) -> "Image.Image":
    from PIL import Image
    return Image.fromarray(img).resize((size, size), Image.NEAREST)


class Renderer:
    """Draws GIF frames of an episode: ground truth, VFM, and the state channels side by side."""

    def __init__(self, env: VfmEnv, show_q: bool = False):
        self.env, self.show_q = env, show_q and env.cfg.action == "spatial"
        self.room = room = env.room  # the room this renderer's ground truth was drawn from
        assert room is not None
        maps, cfg, (hx, hy) = env.maps, env.cfg, interior_half(env.cfg)
        rows, cols = (np.nonzero(np.abs(v) < max(hx, hy) + WALL_THICKNESS_M)[0] for v in (maps.row_y, maps.col_x))
        self.win = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))  # (square: a plan's sides may differ)
        x, y = maps.col_x[self.win[1]][None, :], maps.row_y[self.win[0]][:, None]
        self.truth = truth = np.where((np.abs(x) < hx) & (np.abs(y) < hy), 0, 2).astype(np.uint8)
        *solid, target = room_boxes(cfg, room)  # (each box a vectorised mask)
        for code, (bx, by, bhx, bhy) in [(1, b) for b in solid] + [(3, target)]:
            truth[(np.abs(x - bx) <= bhx) & (np.abs(y - by) <= bhy)] = code
        self.extent = (cols[0], rows[0], PANEL_PX / len(cols))  # for world -> panel coordinates: origin, scale

    def _to_panel(self, xy: np.ndarray) -> list[tuple[float, float]]:
        (c0, r0, scale), (rows, cols) = self.extent, self.env.maps.to_grid(xy)
        return list(zip(((cols - c0) * scale).tolist(), ((rows - r0) * scale).tolist()))

    def image(self, qmap: np.ndarray | None = None, action: int | None = None) -> np.ndarray:
        """One RGB frame of the env's current state (with the Q-map and chosen pixel, if given)."""
        from PIL import Image, ImageDraw
        env, maps, panels = self.env, self.env.maps, self._state_panels(qmap, action)
        size = (max(2 * PANEL_PX, CHANNEL_PX * len(panels)), HEADER_PX * 3 + PANEL_PX + CHANNEL_PX)
        canvas = Image.new("RGB", size, (255, 255, 255))
        vfm = maps.vfm[self.win].astype(float)  # the global VFM, known obstacles in red
        img = _colormap(vfm, "viridis", 8.0)
        img[vfm == 0] = 0
        img[maps.seg[self.win] >= OBSTACLE] = (200, 60, 60)
        canvas.paste(self._room_panel(), (0, 2 * HEADER_PX))
        canvas.paste(_resize(img, PANEL_PX), (PANEL_PX, 2 * HEADER_PX))
        for k, (_, chan) in enumerate(panels):
            canvas.paste(_resize(chan, CHANNEL_PX), (k * CHANNEL_PX, HEADER_PX * 3 + PANEL_PX))
        caption = (f"{env.cfg.label}  seed {env.base_seed}  room {env.episode}  command {env.commands}  explored "
                   f"{int((maps.vfm[maps.room] > 0).sum())} px" + ("  TARGET FOUND" if env.found else ""))
        texts = [((4, 2), caption), ((4, HEADER_PX + 2), "room (truth), explored, path"),
                 ((PANEL_PX + 4, HEADER_PX + 2), "visit frequency map (global)"),
                 *(((k * CHANNEL_PX + 4, 2 * HEADER_PX + PANEL_PX + 2), name) for k, (name, _) in enumerate(panels))]
        d = ImageDraw.Draw(canvas)
        for xy, text in texts:
            d.text(xy, text, fill=(0, 0, 0))
        return np.asarray(canvas)

    def _room_panel(self) -> "Image.Image":
        """The room as it is, the explored floor tinted, the robot's path and pose on top."""
        from PIL import ImageDraw
        env, truth = self.env, TRUTH_COLORS[self.truth]
        truth[(env.maps.vfm[self.win] > 0) & (self.truth == 0)] = EXPLORED_TINT
        draw = ImageDraw.Draw(gt := _resize(truth, PANEL_PX))
        if len(env.trail) > 1:
            draw.line(self._to_panel(np.array(env.trail)), fill=(255, 140, 0), width=2)
        xy, fwd = env.world.xy, np.array([math.cos(env.world.yaw), math.sin(env.world.yaw)])
        left = np.array([-fwd[1], fwd[0]])
        corners = np.array([xy + sx * ROBOT_LENGTH_M / 2 * fwd + sy * ROBOT_WIDTH_M / 2 * left
                            for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
        draw.polygon(self._to_panel(corners), fill=(30, 90, 230))
        draw.line(self._to_panel(np.array([xy, xy + 0.07 * fwd])), fill=(255, 255, 0), width=2)
        return gt

    def _state_panels(self, qmap: np.ndarray | None, action: int | None) -> list[tuple[str, np.ndarray]]:
        """The state channels the network sees, and the Q-map with the chosen pixel (learned methods): (name, image)."""
        s = self.env.state
        panels = [("overhead (state)", SEG_COLORS[s.overhead]),
                  ("robot (state)", _colormap(LOCAL_ROBOT_DISK.astype(float), "gray", 1.0)),
                  ("VFM (state)", _colormap(s.vfm.astype(float), "viridis", 8.0)),
                  ("shortest path (state)", _colormap(s.distance.astype(float), "magma_r", DIST_CAP_M))]
        if not self.env.cfg.use_vfm:
            del panels[2]
        if self.show_q and qmap is None:  # an epsilon-random action, or the reset: no Q-map to show
            panels.append(("Q-map (random action)", np.full((LOCAL_PX, LOCAL_PX, 3), 200, np.uint8)))
        elif self.show_q:
            q = qmap.reshape(LOCAL_PX, LOCAL_PX).astype(float)
            finite = np.isfinite(q)
            lo = q[finite].min() if finite.any() else 0.0
            q = np.where(finite, q, lo) - lo
            img = _colormap(q, "inferno", float(q.max()) or 1.0)
            img[~finite] = (40, 40, 90)  # masked (invalid) actions
            if action is not None:
                i, j = divmod(int(action), LOCAL_PX)
                img[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3] = (0, 255, 0)
            panels.append(("Q-map (spatial action)", img))
        return panels


class FrameSink:
    """At most `limit` frames spread over a whole episode: when full, every other frame goes and
    the capture stride doubles (so a 500-command episode still fits a small GIF)."""

    def __init__(self, limit: int):
        self.limit, self.stride, self.offered, self.frames = limit, 1, 0, []

    def offer(self, draw: Callable[[], np.ndarray], force: bool = False) -> None:
        """Draw and keep a frame if it falls on the stride (or is forced)."""
        self.offered += 1
        if force or self.offered % self.stride == 0:
            self.frames.append(draw())
            if len(self.frames) > self.limit:
                self.frames, self.stride = self.frames[::2], self.stride * 2


def render_episode(cfg: Config, policy: Policy, seed: int, episode: int, out: Path,
                   max_frames: int = 200, frame_ms: int = 120) -> dict[str, Any]:
    """Play one episode and write it as a GIF: a frame per command and a few scans in between."""
    import imageio.v3 as iio
    sink = FrameSink(max_frames)
    with contextlib.closing(VfmEnv(cfg)) as env, torch_threads(EVAL_THREADS):  # the action choices of the eval records
        rng = np.random.default_rng(np.random.SeedSequence([seed, episode, POLICY_STREAM]))
        env.reset(seed=seed, options={"episode": episode})
        renderer = Renderer(env, show_q=isinstance(policy, QPolicy))

        def draw() -> np.ndarray:
            q = getattr(policy, "last_q", None)
            return renderer.image(q, getattr(policy, "last_action", None) if q is not None else None)

        sink.offer(renderer.image, force=True)
        env.on_scan = lambda e: sink.offer(draw) if e.maps.scans % 4 == 0 else None
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(policy(env, rng))
            sink.offer(draw, force=(done := terminated or truncated))
    durations_ms = [frame_ms] * len(sink.frames)
    durations_ms[-1] *= 1 + GIF_HOLD_FRAMES  # one frame: Pillow merges repeated frames into one the same way
    # Encoded in memory, then written as one file: a writer that failed at the disk (full, quota)
    # would raise again from its finaliser, long after the one-line error.
    gif = iio.imwrite("<bytes>", np.stack(sink.frames), extension=".gif", duration=durations_ms, loop=0)
    with atomic_output(out) as tmp:
        tmp.write_bytes(gif)
    return {"frames": len(durations_ms) + GIF_HOLD_FRAMES, "record": info["episode_record"],
            "bytes": out.stat().st_size}


def read_train_log(path: Path) -> list[dict[str, Any]]:
    """The episode lines of a train.jsonl, with the file and line named on a malformed one; a torn last
    line (a run killed mid-write before lines were whole, which a resumed run drops) is read past, said once."""
    rows, lines = [], path.read_text().split("\n")
    for no, text in enumerate(lines, 1):
        if not text.strip():
            continue
        try:
            row = json.loads(text)
            if isinstance(row, dict) and row.get("kind") == "health":
                continue
            rows.append({"step": int(row["step"]), "reward": float(row["reward"]), "length": int(row["length"])})
        except (KeyError, TypeError, ValueError) as exc:  # (json.JSONDecodeError is a ValueError)
            if not isinstance(exc, json.JSONDecodeError) or no < len(lines):  # a whole line: not a torn tail
                raise KitError(f"{path}:{no}: not a train.jsonl episode line") from None
            err.print(f"warning: {path}:{no}: a torn last line (the run stopped mid-write), left out",
                      markup=False, highlight=False)
    return rows


def plot_training(runs: list[Path], out: Path, window: int = 20) -> None:
    """PNG of episode reward and length against environment steps, one line per run directory (a
    colour per method, a line style per training seed)."""
    fig, axes = subplots(1, 2, figsize=(12, 4.5))
    seen: dict[str, int] = {}  # label: its runs so far
    for run in runs:
        log = TrainingRun(run).log
        if not log.is_file():
            raise KitError(f"{run} holds no train.jsonl")
        if not (rows := read_train_log(log)):
            continue
        label, seed = run.name, None
        with contextlib.suppress(KitError, OSError, tomllib.TOMLDecodeError):
            saved = tomllib.loads(TrainingRun(run).config.read_text())
            label, seed = saved.get("label", saved.get("method", run.name)), saved.get("train_seed")
        seen[label] = seen.get(label, 0) + 1  # one colour per method, one line style per training seed of it
        color, style = f"C{list(seen).index(label) % 10}", ("-", "--", ":", "-.")[(seen[label] - 1) % 4]
        steps = np.array([r["step"] for r in rows])
        for ax, key in zip(axes, ("reward", "length")):
            vals = np.array([r[key] for r in rows], float)
            # a trailing mean from the first episode on (else a short run, like ST-COM's few long episodes, has none)
            c, i = np.concatenate([[0.0], np.cumsum(vals)]), np.arange(1, len(vals) + 1)
            lo = np.maximum(i - window, 0)
            ax.plot(steps, (c[i] - c[lo]) / (i - lo), color=color, ls=style,
                    label=label if seed is None else f"{label} t{seed}")
            ax.plot(steps, vals, color=color, alpha=0.12, lw=0.6)
    for ax, key, unit in zip(axes, ("reward", "length"), ("reward", "commands")):
        ax.set(title=f"episode {key} (mean of {window})", xlabel="environment step", ylabel=unit)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", ncol=2 if len(runs) > 6 else 1)
    save_figure(fig, out)


# =====================================================================================
# CLI
# =====================================================================================
# In: the command line. Out: the core commands (train, eval, render, tables, compare, curves, schema) and main(): bad
# input is one line and exit 2, an OS error or an agent's exception one line and exit 1, a signal 130 or 143. Skip on
# a first read: the progress bars.

import click  # noqa: E402  (typer's own dependency; imported here, where the CLI starts)
import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,  # noqa: E402
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.table import Table  # noqa: E402

APP_HELP = ("VFM exploration kit: spatial action maps with visit frequency maps (PyBullet).\n\nexit codes: 0 done; 1 "
            "an OS error (disk full, permissions) or an exception in user code; 2 bad input (one line on stderr); 130 "
            "/ 143 stopped by Ctrl-C / SIGTERM (a rerun resumes)")
app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, help=APP_HELP)
err, out_console = Console(stderr=True, soft_wrap=True), Console(soft_wrap=True)

MethodOpt = typer.Option(..., "--method", "-m", help=f"one of: {', '.join(METHODS)}")
ConfigOpt = typer.Option(None, "--config", "-c", help="TOML profile, e.g. configs/cpu.toml (default: the paper's)")
BudgetOpt = typer.Option(None, "--budget", min=1, help="override command_budget (commands per episode)")
CheckpointOpt = typer.Option(None, "--checkpoint", help="model.pt or checkpoint.pt of a learned method")
CheckpointsOpt = typer.Option([], "--checkpoint", help="model.pt of a learned method; repeat for its other "
                                                     "training seeds (all go into one run directory)")
DeviceOpt = typer.Option(None, "--device", help="cpu, cuda or auto (overrides the config)")
RunDirOpt = typer.Option(..., "--out", "-o", help="run directory (rerun to resume)")
WORKERS_HELP = "processes that play episodes side by side (the same bytes with any number)"
WorkersOpt = typer.Option(2, "--workers", "-w", min=1, help=WORKERS_HELP)
KeysOpt = typer.Option(["grer"], "--key", help=f"metric to compare (repeat): {', '.join(TABLE_KEYS)}")
SetOpt = typer.Option([], "--set", help="override a config field, KEY=VALUE (repeat), e.g. --set penalty=none "
                                        "--set label=sig-no-penalty")
AllowCodeOpt = typer.Option(False, ALLOW_CODE_FLAG, help="run code that a config file or a run folder names (a "
                            "penalty FILE.py:NAME); without it, only code named on this command line runs")


def _config(config: Path | None, method: str, budget: int | None = None, device: str | None = None,
            sets: list[str] = (), run_config: bool = False, allow_code: bool = False, **more: Any) -> Config:
    overrides = {"command_budget": budget, "device": device, **more, **parse_sets(list(sets))}
    return load_config(config, method, overrides, run_config, allow_code)


def _model_config(config: Path | None, method: str, models: list[Path], budget: int | None = None,
                  device: str | None = None, sets: list[str] = (), allow_code: bool = False) -> Config:
    """--config when given; else the profile the models were trained with (model_profile), said in
    one line; else the paper's defaults (a model that does not fit them names the profile that does)."""
    profiles = [model_profile(m) for m in models]
    if config is not None or not models or profiles[0] is None:
        return _config(config, method, budget, device, sets, allow_code=allow_code)
    cfg = _config(profiles[0], method, budget, device, sets, run_config=True, allow_code=allow_code)
    for model, profile in zip(models[1:], profiles[1:]):
        other = None if profile is None else _config(profile, method, budget, device, sets, run_config=True,
                                                     allow_code=allow_code)
        if other is None or dataclasses.replace(other, **{k: getattr(cfg, k) for k in fields_of("run")}) != cfg:
            raise KitError(f"{model} was not trained with the profile of {models[0]} ({profiles[0]}); pass --config")
    err.print(f"no --config: using {profiles[0]}, the config {models[0]} was trained with")
    return cfg


def _summary_table(summary: dict[str, Any]) -> Table:
    table = Table(title=f"{summary['method']}  seed {summary['seed']}  {summary['episodes']} episodes")
    for col in ("metric", "mean", "std", "n"):
        table.add_column(col, justify="right" if col != "metric" else "left")
    fmt = (lambda v: "-" if v is None else f"{v:.3f}")
    for key, st in ((k, summary[k]) for k in ("grer", "ce", "pe", "commands", "explored_px", "distance_m")):
        table.add_row(key, fmt(st["mean"]), fmt(st["std"]), str(st["n"]))
    table.add_row("pe (sum / N)", fmt(summary["pe_sum_over_n"]), "", "")
    table.add_row("failures", str(summary["failures"]), "", str(summary["episodes"]))
    for run, metric in ((summary[k], METRIC_TABLE[k]) for k in RUN_KEYS if summary[k]["longest"] is not None):
        table.add_row(f"longest {metric.name}", str(run["longest"]), "", str(run["n"]))
        table.add_row(f"{metric.name} of {metric.run_of}+", str(run["runs"]), "", str(run["n"]))
    return table


def _progress_bar() -> Progress:
    """A rich progress bar on stderr; off when stderr is no terminal (the callers print plain lines)."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), TextColumn("{task.fields[note]}"), console=err, disable=not err.is_terminal)


def _evaluate_with_progress(factories: list[PolicyFactory], seed: int, episodes: int, out: Path,
                            workers: int, first: int = 0) -> list[dict[str, Any]]:
    """evaluate() with a rich progress bar, or plain lines every 10% when stderr is no terminal."""
    interactive, cfg, total = err.is_terminal, factories[0].cfg, episodes * len(factories)
    with _progress_bar() as progress:
        task = progress.add_task(f"eval {cfg.label} ({workers} worker(s), {EVAL_THREADS} torch thread each)",
                                 total=total, note="")
        t0, count = [time.perf_counter()], [0, 0]  # started at; done at the start, done now

        def on_start(prior: int) -> None:
            if done := min(prior, total):
                err.print(f"resuming {out}: {done} of {total} episode(s) already done")
            progress.update(task, completed=done)
            t0[0], count[:] = time.perf_counter(), [done, done]

        def on_episode(rec: dict[str, Any]) -> None:
            model = "" if rec.get("train_seed") is None else f" (t{rec['train_seed']})"
            last = f"ep {rec['episode']}{model}: {'found' if rec['found'] else 'FAILED'} in {rec['commands']} cmds"
            progress.update(task, advance=1, note=last)
            count[1] += 1
            if not interactive and (count[1] == total or count[1] % max(total // 10, 1) == 0):
                rate = (count[1] - count[0]) / max(time.perf_counter() - t0[0], 1e-9)
                err.print(f"eval {cfg.label}: {count[1]}/{total} episodes, {rate:.2f} episodes/s, {last}")

        return evaluate(factories, seed, episodes, out, on_episode, workers, on_start, first)


@app.command("eval")
def eval_cmd(
    method: str = MethodOpt,
    episodes: int = typer.Option(200, "--episodes", "-n", min=1, help="number of episodes (rooms F..F+N-1)"),
    seed: int = typer.Option(9, "--seed", "-s", min=0, help="room seed (the paper's evaluation: 9)"),
    first: int = typer.Option(0, "--first-room", "-f", min=0, help="F, the first room (the final gate's: "
                              "select_episodes, the first room selection never played)"),
    out: Path = RunDirOpt, config: Path | None = ConfigOpt, budget: int | None = BudgetOpt,
    checkpoints: list[Path] = CheckpointsOpt, device: str | None = DeviceOpt,
    workers: int = typer.Option(1, "--workers", "-w", min=1, help=WORKERS_HELP + "; 1: in this process"),
    sets: list[str] = SetOpt,
    agent: str | None = typer.Option(None, "--agent", help="a plug-in agent, package.module:factory or "
                                     "path/to/file.py:factory (its code runs), played in the method's world"),
    label: str | None = typer.Option(None, "--label", help="the records' name of a plug-in agent (not a method's)"),
    allow_code: bool = AllowCodeOpt,
) -> None:
    """Evaluate a method on seeded rooms: DIR/episodes.jsonl, DIR/summary.json, a summary table.
    Without --config, a model is played with the config it was trained with. With --agent, anyone's
    explorer plays the same rooms under --label (the contract: vfm.py, "Plug-in agents")."""
    if (agent is None) != (label is None):
        raise KitError("--agent and --label go together: a plug-in agent and the name its records carry")
    cfg = _model_config(config, method, checkpoints, budget, device, sets, allow_code)
    if agent is not None and checkpoints:
        raise KitError("--agent plays its own policy; give no --checkpoint with it")
    factories = [agent_factory(agent, cfg, label)] if agent is not None else model_factories(cfg, checkpoints)
    records = _evaluate_with_progress(factories, seed, episodes, out, workers, first)
    out_console.print(_summary_table(summarize(records)))
    out_console.print(f"wrote {out / 'episodes.jsonl'} and {out / 'summary.json'}")


@app.command("schema")
def schema_cmd() -> None:
    """The fields of an episode record (episodes.jsonl, one line per episode): value, unit, what each is."""
    rows = ([f"`{k}`", RECORD_RULES[rule][1], "yes" if required else "no (or null)", unit, what]
            for k, (rule, required, unit, what) in RECORD_SCHEMA.items())
    out_console.print("\n".join(md_table(["field", "value", "required", "unit", "what"], rows)), markup=False,
                      highlight=False)


@app.command("render")
def render_cmd(
    method: str = MethodOpt, seed: int = typer.Option(9, "--seed", "-s", min=0, help="room seed"),
    episode: int = typer.Option(0, "--episode", "-e", min=0, help="room index"),
    out: Path = typer.Option(..., "--out", "-o", help="GIF file to write"),
    config: Path | None = ConfigOpt, budget: int | None = BudgetOpt,
    max_frames: int = typer.Option(200, "--max-frames", min=2,
                                   help="at most this many frames, spread over the episode"),
    checkpoint: Path | None = CheckpointOpt, device: str | None = DeviceOpt, sets: list[str] = SetOpt,
    allow_code: bool = AllowCodeOpt,
) -> None:
    """Render one episode off-screen as a GIF (room, VFM, state channels, Q-map for learned methods).
    Without --config, a model is played with the config it was trained with."""
    if out.suffix.lower() != ".gif":
        raise KitError(f"--out must name a .gif file, got '{out}'")
    cfg = _model_config(config, method, [checkpoint] if checkpoint else [], budget, device, sets, allow_code)
    policy = policy_for(cfg, checkpoint)
    with err.status(f"rendering {cfg.label} seed {seed} room {episode}"):
        result = render_episode(cfg, policy, seed, episode, out, max_frames)
    rec = result["record"]
    out_console.print(f"wrote {out}: {result['frames']} frames, {result['bytes'] / 1e6:.2f} MB; "
                      f"{'found' if rec['found'] else 'failed'} after {rec['commands']} commands, "
                      f"GRER {rec['grer']:.3f}")


class Terminated(BaseException):
    """SIGTERM outside a training loop: unwinds like Ctrl-C (records stay whole), exit code 143."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


def _train_with_progress(cfg: Config, out: Path, workers: int = 2) -> dict[str, Any]:
    """train() with a rich progress bar (a plain line per log when stderr is no terminal); a run stopped by
    Ctrl-C or SIGTERM (its checkpoint saved) exits 130 or 143, a finished one says which model it shipped."""
    if TrainingRun(out).checkpoint.exists():
        err.print(f"resuming {out} from its checkpoint")
    with _progress_bar() as progress:
        total_steps, interactive = cfg.learning_starts + cfg.total_updates, err.is_terminal
        task = progress.add_task(f"train {cfg.label} ({pick_device(cfg.device).type}, {cfg.train_threads} "
                                 "threads)", total=total_steps, note="")

        projected = []

        def on_log(info: dict[str, Any]) -> None:
            if "projected_s" in info and not projected:  # once, after the first updates: no day-long run unsaid
                projected.append(hours := info["projected_s"] / 3600)
                err.print(f"train {cfg.label}: projected {hours:.1f} h of wall-clock to finish at the first updates' "
                          "pace" + (" - more than a day" if hours > 24 else ""), markup=False)
            loss, health = ("-" if info["loss"] is None else f"{info['loss']:.4g}"), info.get("health")
            alive = "" if health is None else (f"  Q spread {health['q_spread']:.3g}"
                                               + ("" if health["healthy"] else " [bold red]UNHEALTHY[/]"))
            text = (f"eps {info['epsilon']:.2f}  loss {loss}{alive}  episodes {info['episode']}  "
                    f"{info['steps_per_s']:.2f} steps/s")
            progress.update(task, completed=info["step"], note=text)
            if not interactive:
                err.print(f"train {cfg.label}: step {info['step']}/{total_steps}, updates {info['updates']}, {text}")

        result = train(cfg, out, on_log)
    if result["status"] == "interrupted":
        err.print(f"interrupted at update {result['updates']}: checkpoint saved in {out}; "
                  "rerun the same command to resume")
        raise typer.Exit(128 + result["signal"])  # 130 or 143, as a shell reports a death by that signal
    sel = result["selected"] = select_model(cfg, out, workers)
    err.print(f"shipped the model at {sel['updates']} updates ({cfg.select_criterion} on {sel['episodes']} rooms "
              f"of seed {sel['seed']}): GRER {sel['grer']:.3f}, {sel['failures']} failed, "
              f"Q spread {sel['q_spread']:.3g}; see {TrainingRun(out).validation}")
    return result


@app.command("train")
def train_cmd(
    method: str = MethodOpt, out: Path = RunDirOpt, config: Path | None = ConfigOpt, device: str | None = DeviceOpt,
    updates: int | None = typer.Option(None, "--updates", min=1, help="override total_updates"),
    workers: int = WorkersOpt,
    train_seed: int | None = typer.Option(None, "--train-seed", min=0,
                                          help="training seed (network init, replay, exploration, rooms)"),
    sets: list[str] = SetOpt, allow_code: bool = AllowCodeOpt,
) -> None:
    """Train a learned method (double DQN) into DIR: checkpoints, a model per checkpoint, train.jsonl
    (episodes and health), TensorBoard; then validate on seed 1 and ship the chosen DIR/model.pt.
    Rerun to resume; without --config, a resumed run keeps its own DIR/config.toml, and a new one is the paper's
    profile, refused where there is no CUDA (days on a CPU). Prints the projected wall-clock after the first updates."""
    run = TrainingRun(out)
    if resumed := config is None and run.config.is_file():
        err.print(f"no --config: resuming with {run.config}, the config the run was started with")
    cfg = _config(run.config if resumed else config, method, device=device, sets=sets,
                  total_updates=updates, train_seed=train_seed, run_config=resumed, allow_code=allow_code)
    if config is None and not resumed and pick_device(cfg.device).type != "cuda":
        raise KitError("without --config, train runs the paper's profile (35,000 updates of the width-64 network: "
                       "days on a CPU) and this machine has no CUDA; pass --config configs/cpu.toml for the CPU "
                       "proxy, or --config configs/paper.toml to run the paper's anyway")
    if warning := slow_bf16_warning([cfg]):
        err.print(warning, markup=False)
    result = _train_with_progress(cfg, out, workers)
    out_console.print(f"trained {cfg.label}: {result['updates']} updates, {result['episodes']} episodes; "
                      f"wrote {run.model} (chosen: {run.selected}), {run.checkpoint}, {run.log}")


@app.command("tables")
def tables_cmd(
    runs: list[Path] = typer.Option(..., "--runs", help="run directories or episodes .jsonl files (repeat)"),
    out: Path = typer.Option(..., "--out", "-o", help="folder for tables.md, tables.csv, figure-4-1.png"),
) -> None:
    """The paper's Tables 4.1-4.4 and Figure 4.1 from episode records, ours beside the paper's."""
    with hold_run_dir(out):
        rows, missing = write_tables(runs, out)
    if missing:
        err.print(f"no runs for: {', '.join(missing)} (left out)")
    print_tables(Artifacts(out))


def print_tables(files: Artifacts, wrote: bool = True) -> None:
    """Show the tables written into a folder (tables.md), and which files hold them."""
    out_console.print(files.tables.read_text(), markup=False, highlight=False)
    if wrote:
        out_console.print(f"wrote {files.tables}, {files.tables_csv}, {files.figure}")


@app.command("compare")
def compare_cmd(
    a: list[Path] = typer.Option(..., "--a", help="method A's records: run directories or .jsonl files "
                                 "(repeat, e.g. one per training seed)"),
    b: list[Path] = typer.Option(..., "--b", help="method B's records on the same rooms (repeat)"),
    keys: list[str] = KeysOpt,
    rooms: str | None = typer.Option(None, "--rooms", help="only rooms FIRST-LAST (e.g. 20-99: those both sides "
                                     "played, or those selection never saw)"),
) -> None:
    """Paired comparisons of A against B on the same rooms (an ablation against its base, say): A - B
    with its 95% bootstrap interval over rooms and training runs, P(A better), a verdict; then every run."""
    ra, rb = one_method_records(a), one_method_records(b)
    if rooms is not None:
        first, dash, last = rooms.partition("-")
        if not (first.isdigit() and dash and last.isdigit() and int(first) <= int(last)):
            raise KitError(f"--rooms {rooms!r}: expected FIRST-LAST, e.g. 20-99")
        ra, rb = on_rooms(ra, rb, set(range(int(first), int(last) + 1)))
    out_console.print("\n".join(comparison_lines(ra, rb, keys)), markup=False, highlight=False)


def comparison_lines(ra: list[dict[str, Any]], rb: list[dict[str, Any]], keys: list[str]) -> list[str]:
    """What compare says of A's records against B's: a line per metric, then every run (appendix_markdown)."""
    if unknown := [key for key in keys if key not in TABLE_KEYS]:
        raise KitError(f"--key: unknown metric '{unknown[0]}'; one of: {', '.join(TABLE_KEYS)}")
    name_a, name_b = row_name(ra[0]), row_name(rb[0])
    if name_a == name_b:
        raise KitError(f"--a and --b both hold {name_a}; compare two methods (give an ablation a label of its own)")
    lines = [_comparison_line(name_a, name_b, compare(ra, rb, key)) for key in keys] + [""]
    return lines + appendix_markdown({name_a: ra, name_b: rb})


def on_rooms(ra: list[dict[str, Any]], rb: list[dict[str, Any]],
             rooms: set[int]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Both sides' records on these rooms only; KitError naming a side left with none."""
    out = [r for r in ra if r["episode"] in rooms], [r for r in rb if r["episode"] in rooms]
    for side, recs, kept in zip("ab", (ra, rb), out):
        if not kept:
            played = sorted({r["episode"] for r in recs})
            raise KitError(f"--{side} ({row_name(recs[0])}) played rooms {played[0]}-{played[-1]}, none of rooms "
                           f"{min(rooms)}-{max(rooms)}")
    return out


@app.command("curves")
def curves_cmd(
    runs: list[Path] = typer.Option(..., "--runs", help="training run directories (repeat the option)"),
    out: Path = typer.Option(..., "--out", "-o", help="PNG file to write"),
    window: int = typer.Option(20, "--window", min=1, help="episodes in the moving average"),
) -> None:
    """Plot training curves (episode reward and length) of one or more runs to a PNG."""
    if out.suffix.lower() != ".png":
        raise KitError(f"--out must name a .png file, got '{out}'")
    plot_training(runs, out, window)
    out_console.print(f"wrote {out}")


KIT_PACKAGES = "torch numpy pybullet scikit-image numba llvmlite gymnasium typer rich imageio matplotlib".split()


def _print_version(value: bool) -> None:
    """--version: the versions that matter for a run's bytes, and the instruction set torch dispatches to."""
    if value:
        versions = " ".join(f"{p} {importlib.metadata.version(p)}" for p in KIT_PACKAGES)
        out_console.print(f"vfm.py: python {platform.python_version()} {versions}; torch CPU capability "
                          f"{torch.backends.cpu.get_cpu_capability()}", markup=False, highlight=False)
        raise typer.Exit()


@app.callback()
def _cli(version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                      help="print the package versions and torch's CPU capability, and exit")) -> None:
    """The kit's own options, before a command."""


# Options renamed so that a name means one thing in every command: (command, old) -> new, the old refused in a line.
RENAMED_OPTIONS = {("bench", "--updates"): "--timed-updates", ("scale", "--paper"): "--paper-profile",
                   ("reproduce", "--train-cpus"): "--train-threads"}


def check_renamed(argv: list[str]) -> None:
    """KitError for an option this command spells otherwise now (RENAMED_OPTIONS)."""
    command = next((a for a in argv if not a.startswith("-")), None)
    for name in (a.split("=", 1)[0] for a in argv if a.startswith("--")):
        if (new := RENAMED_OPTIONS.get((command, name))) is not None:
            raise KitError(f"{command} {name} is now {new} (the same value); {name} means another thing elsewhere")


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; user errors become one line on stderr and exit code 2, never a traceback."""
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        check_renamed(sys.argv[1:] if argv is None else list(argv))
        rv = app(args=argv, prog_name="vfm.py", standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.exceptions.Abort:
        err.print("vfm.py: interrupted")
        return 130
    except PluginError as exc:  # the user's code failed: its own message, where it came from
        print(f"vfm.py: error: {exc}", file=sys.stderr)
        return 1
    except (click.ClickException, KitError) as exc:
        text = exc.format_message() if isinstance(exc, click.ClickException) else exc
        print(f"vfm.py: error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vfm.py: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("vfm.py: terminated (SIGTERM); finished records are kept, rerun to resume", file=sys.stderr)
        return 143
    except OSError as exc:  # the machine's fault (disk full, read-only, permissions): one line
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"vfm.py: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)


# -------------------------------------------------------------------------------------
# compiled kernels (skip on a first read): the planner and the dilation in numba, bit for bit the libraries they replace
# (specified beside Maps). In: a window of costs or a mask; out: cumulative costs, tracebacks, paths, dilated masks.
# -------------------------------------------------------------------------------------


def _jit(fn: Callable) -> Callable:
    """numba.njit, its machine code cached beside vfm.py (or in NUMBA_CACHE_DIR, or the user's cache)
    so that every process on a machine compiles once; where none can be written, compiled in memory."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(fn)


def run_widths(footprint: np.ndarray) -> np.ndarray:
    """Per row of a footprint symmetric about its centre, the half-width of its one centred run of set
    pixels (-1: none): what `dilate` takes."""
    fp = np.asarray(footprint, bool)
    h = fp.shape[0] // 2
    widths = np.array([int(row.sum()) // 2 if row.any() else -1 for row in fp], np.int64)
    centred = np.abs(np.arange(fp.shape[1]) - h)[None, :] <= widths[:, None]
    if fp.shape != (2 * h + 1,) * 2 or not np.array_equal(centred, fp):
        raise ValueError("dilate takes a square, odd footprint whose rows are runs about its centre")
    return widths


@_jit
def dilate(mask: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """ndimage.binary_dilation(mask, footprint) for a footprint given by run_widths: a pixel is set where
    the footprint centred on it covers a set pixel (nothing is set outside the mask). Each distinct
    row width dilates the mask's rows once (a running count), then the rows are OR-ed into place."""
    nr, nc = mask.shape
    h = widths.shape[0] // 2
    out, along = np.zeros((nr, nc), np.bool_), np.zeros((nr, nc), np.bool_)
    for w in np.unique(widths[widths >= 0]):
        for r in range(nr):
            count = 0
            for c in range(min(w, nc)):
                count += mask[r, c]
            for c in range(nc):
                count += mask[r, c + w] if c + w < nc else 0
                count -= mask[r, c - w - 1] if c - w - 1 >= 0 else 0
                along[r, c] = count > 0
        for i in range(widths.shape[0]):
            if widths[i] == w:
                for r in range(max(0, h - i), min(nr, nr + h - i)):
                    out[r] |= along[r + i - h]
    return out


ROBOT_DISK_WIDTHS, SQUARE_WIDTHS = run_widths(ROBOT_FOOTPRINT), run_widths(np.ones((3, 3), bool))


# The planner: scikit-image's MCP_Geometric (fully connected, 2-D) compiled, bit for bit. Its heap keeps values in
# slots 0..n-1 under a tree of pairwise minima (skimage.graph.heap.BinaryHeap; pop, push, lowering: see _plan_search);
# ties follow the slots, so the same heap gives the same tracebacks; each step's cost is summed in the same order.
PLAN_OFFSETS = np.array([(r, c) for r in (-1, 0, 1) for c in (-1, 0, 1) if (r, c) != (0, 0)])  # make_offsets' order
PLAN_STEP_LENGTHS = np.sqrt((PLAN_OFFSETS ** 2).sum(axis=1).astype(np.float64))
PLAN_HEAP_LEVELS = 7  # BinaryHeap(initial_capacity=128); a full heap grows a level, its slots kept
NO_ENDS = np.zeros((0, 2), np.int64)  # plan_costs over the whole window


@_jit
def _heap_fix(values: np.ndarray, levels: int, i: int, settle: bool) -> None:
    """The pairwise minima on the path from leaf i up to the top (BinaryHeap._update_one); settle: the only
    leaf changed was i, so the path stops at the first minimum that stays (those above it depend on it alone)."""
    if i % 2 == 0:
        i -= 1
    for _ in range(levels - 1):
        up = (i - 1) // 2
        least = min(values[i], values[i + 1])
        if settle and values[up] == least:
            return
        values[up] = least
        i = up if up % 2 else up - 1


@_jit
def _heap_grow(values: np.ndarray, slots: np.ndarray, levels: int, count: int) -> tuple:
    """The heap one level deeper, every slot where it was, the minima rebuilt (_add_or_remove_level(1))."""
    grown, grown_slots = np.full(4 << levels, np.inf), np.full(2 << levels, -1, np.int64)
    grown[(2 << levels) - 1:(2 << levels) - 1 + count] = values[(1 << levels) - 1:(1 << levels) - 1 + count]
    grown_slots[:count] = slots[:count]
    for level in range(levels + 1, 1, -1):
        for i in range((1 << level) - 1, (2 << level) - 1, 2):
            grown[(i - 1) // 2] = grown[i] if grown[i] < grown[i + 1] else grown[i + 1]
    return grown, grown_slots, levels + 1


@_jit
def _plan_start(costs: np.ndarray, start_r: int, start_c: int) -> tuple:
    """A search from the start with nothing taken out of its heap yet: (values, slots, slot_of, cum, via,
    meta), meta = [count, levels, a pixel taken out whose neighbours wait to be pushed (-1 none)]."""
    size, levels = costs.size, PLAN_HEAP_LEVELS
    values, slots = np.full(2 << levels, np.inf), np.full(1 << levels, -1, np.int64)  # the heap: see above
    slot_of, cum, via = np.full(size, -1, np.int64), np.full(size, np.inf), np.full(size, -2, np.int64)
    start = start_r * costs.shape[1] + start_c
    via[start], slots[0], slot_of[start] = -1, start, 0
    values[(1 << levels) - 1] = 0.0  # the start costs nothing (MCP_Geometric: use_start_cost = 0)
    _heap_fix(values, levels, (1 << levels) - 1, True)
    return values, slots, slot_of, cum, via, np.array([1, levels, -1], np.int64)


@_jit
def _plan_search(costs: np.ndarray, values: np.ndarray, slots: np.ndarray, slot_of: np.ndarray, cum: np.ndarray,
                 via: np.ndarray, meta: np.ndarray, ends: np.ndarray, first_end: bool) -> tuple:
    """Go on with _plan_start's search until the first of `ends` (first_end) or all of them not yet
    taken out are taken out (no ends: every pixel); cum is set as a pixel is taken out. (values, slots)."""
    nr, nc = costs.shape
    flat, count, levels, here, leaf0 = costs.ravel(), meta[0], meta[1], meta[2], (1 << meta[1]) - 1
    is_end, found, wanted = np.zeros(flat.size, np.bool_), 0, 0
    for k in range(ends.shape[0]):
        is_end[ends[k, 0] * nc + ends[k, 1]] = True
        wanted += cum[ends[k, 0] * nc + ends[k, 1]] == np.inf
    if ends.shape[0] and not wanted:
        return values, slots
    while here >= 0 or count:
        if here < 0:  # pop: down the minima to the lowest slot holding the least value; the last slot moves there
            i = 1
            for _ in range(levels - 1):
                i = 2 * i + 1 + 2 * np.int64(values[i] > values[i + 1])  # (left on a tie)
            i += np.int64(values[i] > values[i + 1])
            here, cum[slots[i - leaf0]], last = slots[i - leaf0], values[i], leaf0 + count - 1
            slot_of[slots[count - 1]], slot_of[here] = i - leaf0, -1
            values[i], slots[i - leaf0], values[last], count = values[last], slots[count - 1], np.inf, count - 1
            _heap_fix(values, levels, i, False)  # (two leaves changed: both paths in full)
            _heap_fix(values, levels, last, False)
            found += is_end[here]
            if is_end[here] and (first_end or found == wanted):
                break  # (its neighbours are pushed when the search goes on)
        row, col = divmod(here, nc)
        for k in range(PLAN_OFFSETS.shape[0]):  # push if lower, each neighbour in make_offsets' order
            r, c = row + PLAN_OFFSETS[k, 0], col + PLAN_OFFSETS[k, 1]
            there = r * nc + c
            if r < 0 or r >= nr or c < 0 or c >= nc or cum[there] != np.inf or flat[there] < 0 or flat[there] == np.inf:
                continue
            value = cum[here] + PLAN_STEP_LENGTHS[k] * 0.5 * (flat[here] + flat[there])
            if value == np.inf or (slot_of[there] != -1 and not values[leaf0 + slot_of[there]] > value):
                continue  # (held: lowered only by a strictly cheaper path)
            if slot_of[there] == -1:  # appended, the heap a level deeper when full (the same slots)
                if count == 1 << levels:
                    values, slots, levels = _heap_grow(values, slots, levels, count)
                    leaf0 = (1 << levels) - 1
                slots[count], slot_of[there], count = there, count, count + 1
            values[leaf0 + slot_of[there]] = value
            _heap_fix(values, levels, leaf0 + slot_of[there], True)
            via[there] = k
        here = -1
    meta[0], meta[1], meta[2] = count, levels, here
    return values, slots


@_jit
def plan_costs(costs: np.ndarray, start_r: int, start_c: int, ends: np.ndarray, first_end: bool) -> tuple:
    """MCP_Geometric(costs, fully_connected=True).find_costs([start], ends, find_all_ends=not first_end)
    (no ends: every pixel): cumulative costs (inf: not reached) and, per pixel, the index into
    PLAN_OFFSETS of the step that reached it (-1 the start, -2 not reached)."""
    values, slots, slot_of, cum, via, meta = _plan_start(costs, start_r, start_c)
    _plan_search(costs, values, slots, slot_of, cum, via, meta, ends, first_end)
    return cum.reshape(costs.shape), via.reshape(costs.shape)


class PlanSearch:
    """plan_costs from the robot over its planning window, run only as far as the paths asked for so far
    need (a pixel's step is final once the search has taken it out of its heap): the same paths."""

    def __init__(self, blocked: np.ndarray, start: tuple[int, int]):
        self.costs = np.where(blocked, np.inf, 1.0)
        self.state = list(_plan_start(self.costs, *start))

    def take(self, ends: np.ndarray) -> None:
        """Search on until every one of `ends` (E, 2) (pixels with a path) is taken out of the heap."""
        ends = np.unique(ends.astype(np.int64), axis=0)  # (_plan_search counts ends, as MCP_Geometric does)
        if (self.state[3][ends[:, 0] * self.costs.shape[1] + ends[:, 1]] == np.inf).any():
            self.state[:2] = _plan_search(self.costs, *self.state, ends, False)

    def path(self, end: tuple[int, int]) -> np.ndarray:
        """plan_path to `end` (a pixel with a path): its pixels (K, 2), from the start."""
        if self.state[3][end[0] * self.costs.shape[1] + end[1]] == np.inf:  # (most are out already: short_plans)
            self.take(np.array([end]))
        return plan_path(self.state[4].reshape(self.costs.shape), *end)


@_jit
def plan_distances(blocked: np.ndarray, start_r: int, start_c: int) -> np.ndarray:
    """plan_costs' cumulative costs over a whole window of unit costs (blocked: inf), bit for bit, by Dial's
    buckets: a step adds 1 or sqrt 2, so once every pixel costing under k has stepped, those costing
    k up to k + 1 are final (none can lower another) and the order among them changes no sum."""
    nr, nc = blocked.shape
    flat, cum, done = blocked.ravel(), np.full(blocked.size, np.inf), np.zeros(blocked.size, np.bool_)
    buckets, fill = np.empty((3, 4 * (nr + nc)), np.int64), np.zeros(3, np.int64)  # floors k..k+2, cyclic
    buckets[0, 0], fill[0], cum[start_r * nc + start_c], floor = start_r * nc + start_c, 1, 0.0, 0
    while fill[0] or fill[1] or fill[2]:
        b = floor % 3
        while fill[b]:
            fill[b] -= 1
            here = buckets[b, fill[b]]
            if done[here] or flat[here]:  # (a blocked start: every step from it costs inf)
                done[here] = True
                continue
            done[here] = True
            row, col = divmod(here, nc)
            for k in range(PLAN_OFFSETS.shape[0]):
                r, c = row + PLAN_OFFSETS[k, 0], col + PLAN_OFFSETS[k, 1]
                there = r * nc + c
                if r < 0 or r >= nr or c < 0 or c >= nc or done[there] or flat[there]:
                    continue
                value = cum[here] + PLAN_STEP_LENGTHS[k]  # (plan_costs' length * 0.5 * (1 + 1), exactly)
                if value < cum[there]:
                    cum[there], to = value, np.int64(value) % 3
                    if fill[to] == buckets.shape[1]:
                        grown = np.empty((3, 2 * buckets.shape[1]), np.int64)
                        grown[:, :buckets.shape[1]] = buckets
                        buckets = grown
                    buckets[to, fill[to]], fill[to] = there, fill[to] + 1
        floor += 1
    return cum.reshape(nr, nc)


@_jit
def plan_path(via: np.ndarray, end_r: int, end_c: int) -> np.ndarray:
    """MCP.traceback(end) of plan_costs' steps: the path's pixels (K, 2), from the start to `end`."""
    path = [(end_r, end_c)]
    r, c = end_r, end_c
    while via[r, c] >= 0:
        r, c = r - PLAN_OFFSETS[via[r, c], 0], c - PLAN_OFFSETS[via[r, c], 1]
        path.append((r, c))
    out = np.empty((len(path), 2), np.int64)
    for j in range(len(path)):
        out[j, 0], out[j, 1] = path[len(path) - 1 - j]
    return out


# #####################################################################################
# THE MACHINERY: everything above is the paper's system and its core commands; everything below
# runs it at scale (reproduce and its stages, ledger and executors, Ray, the gate, shifted worlds,
# the scale study, bench). Nothing above this line names anything below it (tests/test_layout.py).
# #####################################################################################


# =====================================================================================
# reproduce
# =====================================================================================
# In: a profile and an artifacts folder. Out: paper-tables and reproduce: stages (train, gate, eval,
# tables, GIFs, curves), the final gate, the ledger report.json (time per stage, the machines that ran
# it) and the executors (this process, child processes side by side, Ray tasks).

PROFILE_CONFIG = CONFIG_DIR / "cpu.toml"


class PipelineFiles(Artifacts):
    """An artifacts folder as reproduce writes it: Artifacts, its ledger and the final gate's runs, and
    reproduce's work folder (the training runs with their checkpoints, and the stages' logs)."""

    def __init__(self, root: Path, work: Path | None = None):
        super().__init__(root)
        self.work, self.ledger = work, root / "report.json"

    def work_run(self, model: Path) -> TrainingRun:
        """The training run that makes a model, checkpoints and all: WORK/METHOD-tK."""
        return TrainingRun(self.work / model.stem)

    def gate(self, method: str, seed: int) -> EvalRun:
        """The final gate's evaluation of a method's models: OUT/gate/METHOD-seedS."""
        return EvalRun(self.root / "gate" / f"{method}-seed{seed}")


def cpu_facts() -> dict[str, Any]:
    """What bench and report.json say of the CPU beyond the platform: its name, whether bf16 is native,
    and the instruction set torch's kernels dispatch to (AVX2 and AVX512 round floats differently,
    so a training's bytes are those of its thread count and this capability)."""
    return {"cpu_name": torch.cpu.get_capabilities().get("cpu_name"), "bf16_native": cpu_bf16_native(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability()}


@dataclass(frozen=True)
class Stage:
    """One step of `reproduce`: its ledger name, what it runs (run_stage(kind, args)), the stages it needs done
    first, and what it takes of a node. A stage that trains or plays carries its config, resolved."""

    name: str  # the ledger's name: "train METHOD-tK", "eval METHOD", "tables", "gif METHOD", "curves"
    kind: str  # a key of STAGE_KINDS
    args: "TrainArgs | PlayArgs | GatherArgs"  # its kind's: sent as a dict of primitives (JSON, a Ray pickle)
    needs: tuple[str, ...] = ()  # stages whose outputs this one reads
    cpus: int = 1  # cores it uses (a training: torch threads; an evaluation: its worker processes)
    gpus: float = 0.0  # GPUs it uses (a training on cuda)
    seeds: tuple[int, ...] = ()  # a learned method's gate or evaluation: the training seeds of the models it plays
    of: tuple[int, ...] = ()  # ... and all of the method's (the ledger's entry is done once every one is merged in)


@dataclass(frozen=True)
class TrainArgs:
    """A training stage's arguments: paths as strings, the config as its resolved TOML (config_to_toml)."""

    config: str  # the run's resolved config, train_seed included
    method: str
    run: str  # WORK/METHOD-tK: the training run, checkpoints and all
    model: str  # OUT/models/METHOD-tK.pt: where its chosen model ships
    logs: str  # OUT/training/METHOD-tK: where its records ship
    workers: int  # validation processes (the config's train_threads)

    def cfg(self) -> Config:
        """The resolved config, validated."""
        return config_from_toml(self.config, f"stage config of {self.method}")


@dataclass(frozen=True)
class PlayArgs:
    """An evaluation's, a gate's or a GIF's arguments: a method's models played on rooms of a seed."""

    config: str  # the method's resolved config
    method: str
    checkpoints: list[str]  # one model per training seed (none for RAND and FRONTIER)
    seed: int
    episodes: int = 1  # rooms per model
    workers: int = 1  # episodes in parallel processes
    run_dir: str = ""  # the evaluation's folder (eval, gate)
    gif: str = ""  # the GIF to write (gif: room 0 of the first model)
    alarm_only: bool = False  # gate: a model that is not loop-free is reported, not a stop (ablate)

    cfg = TrainArgs.cfg

    def paths(self) -> list[Path]:
        """The model files."""
        return [Path(p) for p in self.checkpoints]


@dataclass(frozen=True)
class GatherArgs:
    """A stage that gathers others' outputs: the tables (evaluation folders -> OUT) or the training
    curves (training records -> a PNG)."""

    runs: list[str]
    out: str


def _run_train(a: TrainArgs) -> None:
    run, model, logs = TrainingRun(Path(a.run)), Path(a.model), Path(a.logs)
    if not run.finished.exists():  # (a stage that died after dropping its checkpoint: just copy)
        _train_with_progress(a.cfg(), run.root, a.workers)
    make_dir(model.parent)
    copy_atomic(run.model, model)
    # the records ship at once (WORK's checkpoints are too big to ship, and a finished stage must not need them)
    for name in TrainingRun.SHIPPED:
        copy_atomic(run.root / name, logs / name)
    drop_checkpoint(run)


def gate_verdicts(cfg: Config, checkpoints: list[Path], records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The gate on each model: its failures, longest stuck run and plateau share on select_seed's
    rooms, whether it is loop-free (stuck < GATE_MAX_STREAK, plateau <= GATE_PLATEAU_MAX) and whether it
    passes (loop-free and 0 failures); and its barren runs (a loop that moves: an alarm, never a stop)."""
    runs = by_training_run(records)
    out = []
    for f in model_factories(cfg, checkpoints):
        recs = runs.get(f.cfg.train_seed, [])
        net = load_qnet(f.checkpoint, f.cfg, torch.device("cpu"))
        with torch_threads(EVAL_THREADS):
            plateau = network_health(net, f.cfg, torch.device("cpu"), health_probes(f.cfg))["plateau"]
        fails, stuck, barren = count_failures(recs), run_summary(recs, "stuck"), run_summary(recs, "barren")
        loop_free = bool(recs) and longest(stuck) < GATE_MAX_STREAK and plateau <= GATE_PLATEAU_MAX
        out.append({"model": str(f.checkpoint), "train_seed": f.cfg.train_seed, "rooms": len(recs), "failures": fails,
                    "stuck": stuck, "plateau": plateau, "loop_free": loop_free, "passed": loop_free and fails == 0,
                    "barren": barren, "barren_alarm": bool(barren["runs"])})
    return out


def barren_alarm(verdict: dict[str, Any], seed: int) -> str:
    """The gate's line for a model with barren runs: a loop that keeps moving is the method's behaviour."""
    barren = verdict["barren"]
    return (f"gate alarm: {Path(verdict['model']).name} had a barren run of {BARREN_RUN_COMMANDS} or more commands "
            f"(each marking < {BARREN_NEW_PX} new px) in {barren['runs']} of {verdict['rooms']} rooms of seed "
            f"{seed} (longest {barren['longest']}): a loop that moves, reported, not a stop")


def play_parts(a: PlayArgs, first: int = 0) -> None:
    """Play a stage's models on its rooms into its folder: RAND's or FRONTIER's at once; a learned method's one model
    at a time, each into a part folder of its own merged into the method's (merge_part): the files one run of all of
    them writes, whichever of a point's models a run plays."""
    cfg, into = a.cfg(), EvalRun(Path(a.run_dir))
    if not a.checkpoints:
        _evaluate_with_progress(model_factories(cfg, []), a.seed, a.episodes, into.root, a.workers, first)
        return
    if into.config.exists() and _without_seed(into.config.read_text()) != _without_seed(config_to_toml(cfg)):
        raise KitError(f"{into.root} holds a run with a different config ({into.config}); use another --out")
    for f in model_factories(cfg, a.paths()):
        part = EvalRun(into.root / PARTS_DIR / f"t{f.cfg.train_seed}")
        if not part.root.exists() and merged_already(into, f, a.episodes):  # (a part left behind: merged again)
            continue
        _evaluate_with_progress([f], a.seed, a.episodes, part.root, a.workers, first)
        merge_part(part, into, a.episodes)


def merged_already(into: EvalRun, f: PolicyFactory, episodes: int) -> bool:
    """Whether a method's folder holds this model's records (merge_part): a rerun skips it. One that holds another
    model of its training seed, or another number of its rooms, is refused."""
    held = json.loads(into.source.read_text())["models"] if into.source.exists() else []
    was = next((m for m in held if m["train_seed"] == f.cfg.train_seed), None)
    if was is None:
        return False
    if was["sha256"] != model_source(f)["sha256"]:
        raise KitError(f"{into.root} holds episodes of another model of training seed {f.cfg.train_seed} "
                       f"({into.source}); use another --out")
    if (n := sum(r["train_seed"] == f.cfg.train_seed for r in parse_records(into.records))) != episodes:
        raise KitError(f"{into.records} holds {n} episodes of training seed {f.cfg.train_seed}, not {episodes}: "
                       f"play its models on as many rooms, or choose another --out")
    return True


PARTS_DIR = "parts"  # a method's folder holds its models' part folders while they are played (merge_part)


def merge_part(part: EvalRun, into: EvalRun, episodes: int) -> None:
    """One model's evaluation (a folder of it alone) into its method's folder as one run of all its models writes
    it: records and models in training-seed order, the first model's config, the summary of all (play_parts refused
    a folder of another config first); then the part goes (a rerun merges again: the same files)."""
    with hold_run_dir(into.root):
        _merge_part(part, into, episodes)
    shutil.rmtree(part.root)
    with contextlib.suppress(OSError):
        part.root.parent.rmdir()  # (once the last part is in)


def _merge_part(part: EvalRun, into: EvalRun, episodes: int) -> None:
    mine, new = json.loads(part.source.read_text()), parse_records(part.records)[:episodes]  # (as evaluate counts)
    seed = mine["models"][0]["train_seed"]
    held = parse_records(into.records) if into.records.exists() else []  # (its config: checked by play_parts)
    records = _merged(held, new)
    atomic_write_text(into.records, "".join(json.dumps(r) + "\n" for r in records))
    was = json.loads(into.source.read_text())["models"] if into.source.exists() else []
    atomic_write_text(into.source, json.dumps({**mine, "models": _merged(was, mine["models"])}, indent=2) + "\n")
    if seed <= min((r["train_seed"] for r in held), default=seed):
        atomic_write_text(into.config, part.config.read_text())
    atomic_write_text(into.summary, json.dumps(summarize(records), indent=2) + "\n")


def _merged(held: list[dict[str, Any]], mine: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Entries of a method's models (records, sources, verdicts: each names its train_seed): those `held` of the
    models `mine` has none of, and `mine`, in training-seed order (a model's own keep theirs: rooms in order)."""
    seeds = {v["train_seed"] for v in mine}
    return sorted([v for v in held if v["train_seed"] not in seeds] + mine, key=lambda v: v["train_seed"])


def _without_seed(config_text: str) -> str:
    """A resolved config but its train_seed line: what a method's models share."""
    return re.sub(r"(?m)^train_seed = .*$", "", config_text)


def _run_gate(a: PlayArgs) -> None:
    """The final gate (an alarm, not a filter): every model that would ship plays gate_episodes rooms of
    select_seed that selection never played (from room select_episodes on); one with a stuck run or a
    plateau stops reproduce, to be fixed on seed 1 and the run restarted; failures of a loop-free model
    are said in one line and kept in gate.json."""
    cfg, run_dir = a.cfg(), EvalRun(Path(a.run_dir))
    play_parts(a, cfg.select_episodes)
    verdicts = gate_verdicts(cfg, a.paths(), parse_records(run_dir.records))
    held = json.loads(run_dir.gate.read_text()) if run_dir.gate.exists() else []  # (the point's other models)
    atomic_write_text(run_dir.gate, json.dumps(_merged(held, verdicts), indent=1) + "\n")
    for v in (v for v in verdicts if v["loop_free"] and not v["passed"]):
        err.print(f"gate: {Path(v['model']).name} failed {v['failures']} of {v['rooms']} rooms of seed {a.seed} "
                  f"with no stuck run of {GATE_MAX_STREAK} (longest {longest(v['stuck'])}) and no plateau: "
                  f"the method's result, reported, not a stop ({run_dir.gate})", markup=False, highlight=False)
    for v in (v for v in verdicts if v["barren_alarm"]):
        err.print(barren_alarm(v, a.seed), markup=False, highlight=False)
    for v in (v for v in verdicts if not v["loop_free"] and a.alarm_only):
        err.print(f"gate alarm: {Path(v['model']).name} is not loop-free on {v['rooms']} rooms of seed {a.seed} "
                  f"(longest stuck run {longest(v['stuck'])}, plateau {v['plateau']:.3f}): the variant's result, "
                  f"reported ({run_dir.gate})", markup=False, highlight=False)
    if not a.alarm_only and (v := next((v for v in verdicts if not v["loop_free"]), None)) is not None:
        raise KitError(f"gate: {Path(v['model']).name} failed on {v['rooms']} rooms of seed {a.seed} ({v['failures']} "
                       f"failures, longest stuck run {longest(v['stuck'])}, plateau {v['plateau']:.3f}; needs "
                       f"0, < {GATE_MAX_STREAK}, <= {GATE_PLATEAU_MAX}): find the cause on seed 1, fix it, and start "
                       f"the final run again ({run_dir.gate})")


def _run_gif(a: PlayArgs) -> None:
    f = model_factories(a.cfg(), a.paths())[0]
    render_episode(f.cfg, f(), a.seed, 0, Path(a.gif))


@dataclass(frozen=True)
class StageKind:
    """What a kind of stage runs, with what arguments, the phase of the run its time counts in
    (wall_seconds), and whether it gathers other stages' outputs (then it is redone when they change)."""

    run: Callable[[Any], Any]
    args: type  # TrainArgs, PlayArgs or GatherArgs
    phase: str
    gathers: bool = False


STAGE_KINDS: dict[str, StageKind] = {
    "train": StageKind(_run_train, TrainArgs, "train"), "eval": StageKind(play_parts, PlayArgs, "eval"),
    "gate": StageKind(_run_gate, PlayArgs, "eval"),
    "tables": StageKind(lambda a: write_tables([Path(p) for p in a.runs], Path(a.out)), GatherArgs, "outputs", True),
    "gif": StageKind(_run_gif, PlayArgs, "outputs"),
    "curves": StageKind(lambda a: plot_training([Path(p) for p in a.runs], Path(a.out)), GatherArgs, "outputs", True),
}
PHASES = ("train", "eval", "outputs")  # wall_seconds's phases, in the order a run goes through them


def run_stage(kind: str, args: Any) -> None:
    """Run one stage of `reproduce` (or `paper-tables`) here: its arguments typed, or as the dict of
    primitives a child process or a Ray task receives (a key the kind does not take is one KitError)."""
    typed = STAGE_KINDS[kind].args
    if isinstance(args, dict):
        try:
            args = typed(**args)
        except TypeError as exc:
            raise KitError(f"stage {kind}: {exc}") from None
    elif not isinstance(args, typed):
        raise KitError(f"stage {kind}: its arguments are not a {typed.__name__}")
    STAGE_KINDS[kind].run(args)


def ray_stage_task(kind: str, args: dict[str, Any], cwd: str) -> float:
    """A stage as a Ray task: in the driver's folder (relative paths mean the same), on the CPUs
    it declared (a training's train_threads, an evaluation's workers); returns its seconds."""
    os.chdir(cwd)
    t = time.perf_counter()
    run_stage(kind, args)
    return time.perf_counter() - t


def train_stage_name(model: Path) -> str:
    """The ledger's name of the training run that makes a model (METHOD-tK.pt)."""
    return f"train {model.stem}"


def eval_stage_name(method: str) -> str:
    """The ledger's name of a method's evaluation (all its training seeds)."""
    return f"eval {method}"


def method_configs(config: Path, overrides: dict[str, Any], methods: tuple[str, ...] = METHODS,
                   allow_code: bool = False) -> dict[str, Config]:
    """Each method's config under one profile and overrides, resolved and validated once: what its stages carry."""
    return {m: load_config(config, m, overrides, allow_code=allow_code) for m in methods}


def _play_args(cfg: Config, checkpoints: list[Path], **more: Any) -> PlayArgs:
    """A stage's arguments to play a method's models: its resolved config and the model files."""
    return PlayArgs(config=config_to_toml(cfg), method=cfg.method, checkpoints=[str(p) for p in checkpoints], **more)


def eval_stages(cfgs: dict[str, Config], files: Artifacts, seed: int, episodes: int, workers: int,
                chosen: dict[str, list[Path]] | None = None) -> list[Stage]:
    """One evaluation stage per method of `cfgs`, into OUT/METHOD-seedS (learned ones need MODELS/METHOD-tK.pt or the
    `chosen` models; all of a method's training seeds in one run); a learned method without models is left out."""
    stages = []
    for method, cfg in cfgs.items():
        checkpoints = [] if method not in LEARNED_METHODS else (
            chosen[method] if chosen and method in chosen else files.shipped(method))
        if method in LEARNED_METHODS and not checkpoints:
            continue
        args = _play_args(cfg, checkpoints, seed=seed, episodes=episodes, workers=workers,
                          run_dir=str(files.evaluation(cfg.label, seed).root))
        needs = tuple(train_stage_name(p) for p in checkpoints) if chosen else ()  # reproduce trains them
        stages.append(Stage(eval_stage_name(cfg.label), "eval", args, needs, cpus=workers,
                            **model_seeds(cfg, checkpoints)))
    return stages


def model_seeds(cfg: Config, models: list[Path]) -> dict[str, tuple[int, ...]]:
    """A learned method's gate or evaluation stage's seeds (those of its models) and of (all its training seeds)."""
    return {"seeds": tuple(map(Artifacts.seed_of, models)), "of": tuple(training_seeds(cfg))} if models else {}


def gate_stages(cfgs: dict[str, Config], files: PipelineFiles, workers: int,
                chosen: dict[str, list[Path]], alarm_only: bool = False) -> list[Stage]:
    """A gate stage per learned method with gate_episodes > 0: all its models on gate_episodes rooms of select_seed
    from room select_episodes on (none that selection played), into OUT/gate/LABEL-seedS, after its trainings;
    alarm_only: a model that is not loop-free is said and kept in gate.json, not a stop (an ablation's finding)."""
    return [Stage(f"gate {cfg.label}", "gate", _play_args(
        cfg, models, seed=cfg.select_seed, episodes=cfg.gate_episodes, workers=workers, alarm_only=alarm_only,
        run_dir=str(files.gate(cfg.label, cfg.select_seed).root)), tuple(train_stage_name(p) for p in models),
        cpus=workers, **model_seeds(cfg, models))
        for m, models in chosen.items() for cfg in [cfgs[m]] if cfg.gate_episodes]


def tables_stage(evals: list[Stage], files: Artifacts) -> Stage:
    """Tables 4.1-4.4 and Figure 4.1 from the evaluation stages' runs."""
    return Stage("tables", "tables", GatherArgs(runs=[s.args.run_dir for s in evals], out=str(files.root)),
                 tuple(s.name for s in evals))


def train_stages(cfgs: dict[str, Config], files: PipelineFiles, train_gpus: float) -> list[Stage]:
    """Every training run of the learned methods of `cfgs` (train_seeds each), into WORK/METHOD-tK,
    its model shipped to OUT/models/ and its records to OUT/training/. A training stage uses its
    config's train_threads cores throughout (its validation runs that many workers too)."""
    stages = []
    for method, cfg in ((m, c) for m, c in cfgs.items() if m in LEARNED_METHODS):
        for k in training_seeds(cfg):
            model = files.model(cfg.label, k)
            args = TrainArgs(config=config_to_toml(validate_config(dataclasses.replace(cfg, train_seed=k))),
                             method=method, run=str(files.work_run(model).root), model=str(model),
                             logs=str(files.training(model).root), workers=cfg.train_threads)
            stages.append(Stage(train_stage_name(model), "train", args, cpus=cfg.train_threads, gpus=train_gpus))
    return stages


def reproduce_stages(cfgs: dict[str, Config], files: PipelineFiles, seed: int, episodes: int, workers: int,
                     train_gpus: float) -> list[Stage]:
    """reproduce's stages for `cfgs`' methods in a local run's order: the learned ones' training runs, their gates,
    each evaluation, the tables, a GIF per method (room 0, its first training seed's model), the training curves."""
    trains = train_stages(cfgs, files, train_gpus)
    chosen: dict[str, list[Path]] = {}  # each method's models, whatever else OUT/models holds
    for s in trains:
        chosen.setdefault(s.args.method, []).append(Path(s.args.model))
    gates = gate_stages(cfgs, files, workers, chosen)
    evals = eval_stages(cfgs, files, seed, episodes, workers, chosen=chosen)
    evals = [dataclasses.replace(s, needs=s.needs + tuple(g.name for g in gates if g.args.method == s.args.method))
             for s in evals]  # no seed-9 evaluation of a method before its models passed the gate
    stages = trains + gates + evals + [tables_stage(evals, files)]
    # a GIF after its method's seed-9 evaluation, so no model plays a room of seed 9 before its gate
    stages += [Stage(f"gif {m}", "gif", _play_args(c, chosen.get(m, [])[:1], seed=seed, gif=str(files.gif(m))),
                     (eval_stage_name(m),)) for m, c in cfgs.items()]
    if trains:
        stages.append(Stage("curves", "curves", GatherArgs(runs=[s.args.logs for s in trains], out=str(files.curves)),
                            tuple(s.name for s in trains)))
    return stages


def point_part(stages: list[Stage], only: set[int]) -> list[Stage]:
    """reproduce's stages (reproduce_stages) for the models of some of the learned methods' training seeds: their
    trainings, gates and evaluations of them alone (merged into the methods' folders: play_parts), the baselines,
    the tables, a method's GIF where its first model is among them, and the curves of every training shipped so
    far; each such run leaves the point's files as one run of all of it writes them. A seed it lacks: KitError."""
    for s in (s for s in stages if s.of and not only <= set(s.of)):
        raise KitError(f"--train-seed {min(only - set(s.of))}: not a training seed of {s.args.method} "
                       f"({', '.join(map(str, s.of))})")
    part, model_of = [], {s.name: Path(s.args.model) for s in stages if s.kind == "train"}
    for s in stages:
        if s.kind == "train" and Artifacts.seed_of(model_of[s.name]) not in only:
            continue
        if s.kind in ("gate", "eval", "gif") and s.args.checkpoints:
            mine = [p for p in s.args.paths() if Artifacts.seed_of(p) in only]
            if not mine or (s.kind == "gif" and mine[0] != s.args.paths()[0]):
                continue
            s = dataclasses.replace(s, args=dataclasses.replace(s.args, checkpoints=[str(p) for p in mine]),
                                    needs=tuple(n for n in s.needs if n not in model_of or model_of[n] in mine),
                                    seeds=tuple(map(Artifacts.seed_of, mine)) if s.seeds else ())
        if s.kind == "curves":  # (every training shipped so far; redone after this run's)
            runs = [r for r in s.args.runs if Path(r, "train.jsonl").exists() or Artifacts.seed_of(Path(r)) in only]
            s = dataclasses.replace(s, args=dataclasses.replace(s.args, runs=runs),
                                    needs=tuple(n for n in s.needs if Artifacts.seed_of(model_of[n]) in only))
        part.append(s)
    return part


@app.command("paper-tables")
def paper_tables_cmd(
    out: Path = typer.Option(Path("artifacts"), "--out", "-o", help="artifacts folder (models/ inside); the default "
                             "is the committed one: its tables and figure are rewritten"),
    config: Path = typer.Option(PROFILE_CONFIG, "--config", "-c", help="the profile the models were trained with"),
    seed: int = typer.Option(9, "--seed", "-s", min=0, help="room seed (the paper's: 9)"),
    episodes: int = typer.Option(200, "--episodes", "-n", min=1, help="episodes per method"),
    workers: int = WorkersOpt, budget: int | None = BudgetOpt,
    models: Path | None = typer.Option(None, "--models", help="folder of METHOD-tK.pt models (default: OUT/models)"),
    sets: list[str] = SetOpt, allow_code: bool = AllowCodeOpt,
) -> None:
    """Evaluate every method available (RAND, FRONTIER, and learned ones from MODELS/METHOD-tK.pt),
    then write OUT/tables.md, OUT/tables.csv and OUT/figure-4-1.png."""
    if models is not None and not models.is_dir():
        raise KitError(f"--models: no folder '{models}'")
    cfgs = method_configs(config, {"command_budget": budget, **parse_sets(sets)}, allow_code=allow_code)
    files = Artifacts(out, models=models)
    with hold_run_dir(out):
        evals = eval_stages(cfgs, files, seed, episodes, workers)
        for m in (m for m in LEARNED_METHODS if eval_stage_name(m) not in {s.name for s in evals}):
            k = cfgs[m].train_seed
            err.print(f"left out {m}: no {files.model(m, k).with_name(f'{m}-tK.pt')}; make one with `python vfm.py "
                      f"train --method {m} --config {config} --train-seed {k} --out runs/{m}-t{k}` and copy "
                      f"runs/{m}-t{k}/model.pt to {files.model(m, k)}")
        for s in evals + [tables_stage(evals, files)]:
            run_stage(s.kind, s.args)
    print_tables(files)


def read_ledger(out: Path) -> dict[str, Any] | None:
    """OUT/report.json, the ledger of an earlier reproduce into OUT (None when there is none)."""
    path = PipelineFiles(out).ledger
    try:
        return json.loads(path.read_text()) if path.exists() else None
    except json.JSONDecodeError:
        raise KitError(f"{path} is damaged; remove it to start the pipeline over") from None


def reproduce_methods(text: str, out: Path) -> tuple[str, ...]:
    """--methods (comma-separated method names; KitError on an unknown one) and those an earlier reproduce into OUT
    took on (its ledger lists their evaluations), in the kit's order: a point run a part at a time keeps its earlier
    parts in the run (their finished stages are skipped), so its tables and curves cover them all."""
    names = [t.strip() for t in text.split(",") if t.strip()] or [text]
    for name in names:
        try:
            Config().with_method(name)  # the one check (and message) of a method's name
        except KitError as exc:
            raise KitError(f"--methods: {exc}") from None
    stages = (read_ledger(out) or {}).get("stages", {})
    if earlier := [m for m in METHODS if eval_stage_name(m) in stages and m not in names]:
        err.print(f"{PipelineFiles(out).ledger} holds {', '.join(earlier)} too: kept in the run (finished stages are "
                  "skipped), so its tables and curves cover every method of the ledger", markup=False)
    return tuple(m for m in METHODS if m in names or m in earlier)


class Reproduction:
    """The reproduce pipeline's ledger: which stages are done and how long each took, in
    OUT/report.json, so a rerun skips finished stages and resumes an interrupted one."""

    def __init__(self, files: PipelineFiles, config: Path, stages: list[Stage], cores: int | None = None,
                 order: list[str] | None = None):
        self.path = files.ledger
        make_dir(files.root)
        self.report: dict[str, Any] = read_ledger(files.root) or {"stages": {}}
        self.report["profile"] = str(config)
        earlier = self.report["stages"]  # the ledger lists the stages in the local run's order, however they run
        names = [*(order or []), *(s.name for s in stages)]  # (order: the whole point's, of which this run is part)
        self.report["stages"] = {n: earlier.get(n, {"done": False, "seconds": 0.0}) for n in names if n in earlier
                                 or n in {s.name for s in stages}}
        self.report["stages"].update((n, e) for n, e in earlier.items() if n not in self.report["stages"])
        self.seeds = {s.name: (s.seeds, s.of) for s in stages if s.seeds}  # a method's models: those this run plays
        self.gathers = {s.name: list(s.needs) for s in stages if STAGE_KINDS[s.kind].gathers}
        for name, needs in self.gathers.items():  # a stage that gathers others' outputs is redone when they change
            if self.report["stages"][name].get("needs") != needs or not all(self.done(n) for n in needs):
                self.report["stages"][name]["done"] = False
        self.phase_of = {s.name: STAGE_KINDS[s.kind].phase for s in stages}
        self.wall_before = dict(self.report.get("wall_seconds", {}))  # earlier invocations' wall-clock
        self.started = time.perf_counter()
        self.spans: list[tuple[str, float, float]] = []  # (phase, start, end): this invocation's stages
        self.machine = {"platform": platform.platform(), "processor": platform.machine(), **cpu_facts(),
                        "cpu_count": os.cpu_count(), "cores_used": cores,
                        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}

    def done(self, name: str) -> bool:
        """Whether a stage has finished (in this run or an earlier one); a method's gate or evaluation: for the models
        this run plays (its entry lists the training seeds merged so far; it is done once all are)."""
        entry = self.report["stages"].get(name, {"done": False})  # (a need no run of this ledger has: not done)
        if name in self.seeds and "seeds" in entry:
            return set(self.seeds[name][0]) <= set(entry["seeds"])
        return bool(entry["done"])

    def record(self, name: str, seconds: float, done: bool = True) -> None:
        """Add a stage's seconds (summed across resumes) and whether it finished, and its span of
        wall-clock time (it ended now); saved at once."""
        entry = self.report["stages"][name]
        entry["done"] = done
        if done and name in self.seeds:
            seeds, of = self.seeds[name]
            entry["seeds"] = sorted({*entry.get("seeds", ()), *seeds})
            entry["done"] = set(of) <= set(entry["seeds"])
        if done and name in self.gathers:
            entry["needs"] = self.gathers[name]  # what it gathered, so a run with more redoes it
        entry["seconds"] = round(entry["seconds"] + seconds, 2)
        now = time.perf_counter()
        self.spans.append((self.phase_of[name], now - seconds, now))
        if done:
            self._credit_machine(name)
        self._save()

    def _credit_machine(self, name: str) -> None:
        """List the stage under the machine that finished it (a stage redone, as the tables are, under
        the last), in the ledger's order: a run resumed or run in parts may cross machines, and a
        training's bytes depend on the CPU (`cpu_facts`); stages side by side finish in any order."""
        machines = self.report.get("machines", [])
        for m in machines:
            m["stages"] = [n for n in m["stages"] if n != name]
        if (here := next((m for m in machines if m["machine"] == self.machine), None)) is None:
            machines.append(here := {"machine": self.machine, "stages": []})
        here["stages"] = sorted([*here["stages"], name], key=list(self.report["stages"]).index)
        self.report["machines"] = [m for m in machines if m["stages"]]

    def wall_seconds(self) -> dict[str, float]:
        """Wall-clock seconds of the whole run and of each phase (the time in which at least one of its stages ran),
        summed over the invocations that resumed it: parallel stages lower these, not the stages' own seconds."""
        wall = {"total": time.perf_counter() - self.started}
        for phase in PHASES:
            covered, reach = 0.0, -math.inf
            for a, b in sorted((a, b) for p, a, b in self.spans if p == phase):  # the union of its stages' spans
                covered += max(b - max(a, reach), 0.0)
                reach = max(reach, b)
            wall[phase] = covered
        return {k: round(v + self.wall_before.get(k, 0.0), 2) for k, v in wall.items()}

    def ready(self, todo: list[Stage], running: Any) -> list[Stage]:
        """The stages of `todo` whose needs are done; KitError when none is and nothing runs (they
        wait on stages that are not in the run)."""
        ready = [s for s in todo if all(self.done(n) for n in s.needs)]
        if not ready and not running:
            raise KitError(f"stages wait on stages that are not in the run: {', '.join(s.name for s in todo)}")
        return ready

    def pending(self, stages: list[Stage]) -> list[Stage]:
        """The stages still to run, in order; the finished ones are named as done."""
        for s in (s for s in stages if self.done(s.name)):
            err.print(f"[done] {s.name}", markup=False)
        return [s for s in stages if not self.done(s.name)]

    @property
    def total_s(self) -> float:
        """Seconds spent in all stages so far."""
        return float(sum(e["seconds"] for e in self.report["stages"].values()))

    def finish(self, cfgs: dict[str, Config]) -> None:
        """Record package versions, config hashes and the machine (this invocation's; `machines` says
        which machine finished which stage)."""
        self.report.update(
            total_seconds=round(self.total_s, 2), packages={p: importlib.metadata.version(p) for p in KIT_PACKAGES},
            python=platform.python_version(),
            config_sha256={m: hashlib.sha256(config_to_toml(c).encode()).hexdigest() for m, c in cfgs.items()},
            machine={**self.machine, "train_threads": sorted({c.train_threads for c in cfgs.values()})})
        self._save()

    def _save(self) -> None:
        self.report["wall_seconds"] = self.wall_seconds()
        atomic_write_text(self.path, json.dumps(self.report, indent=2) + "\n")


class StageProcess:
    """A stage run as `vfm.py stage KIND ARGS` in a child process of its own session (a Ctrl-C
    reaches it once, forwarded): its output goes line by line to WORK/logs/NAME.log and a queue."""

    def __init__(self, s: Stage, log: Path, lines: Any):
        self.stage, self.log, self.started, self.last = s, log, time.perf_counter(), ""
        make_dir(log.parent)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}  # whole lines, as they come
        argv = [sys.executable, str(KIT_DIR / "vfm.py"), "stage", s.kind, json.dumps(dataclasses.asdict(s.args))]
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=env, start_new_session=True)
        self.reader = threading.Thread(target=self._read, args=(lines,), daemon=True)
        self.reader.start()

    def _read(self, lines: Any) -> None:
        with open(self.log, "w") as fh:
            for line in self.proc.stdout:
                fh.write(line)
                fh.flush()
                if line.strip():
                    self.last = line.rstrip()
                    lines.put((self.stage.name, self.last))

    @property
    def seconds(self) -> float:
        """Wall-clock seconds since it started."""
        return time.perf_counter() - self.started

    def stop(self, sig: int, timeout_s: float = 120) -> None:
        """Ask it to stop (a training saves a checkpoint, an evaluation keeps its whole records) and wait: it gets
        timeout_s to save its state before it is killed."""
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def ray_connect(address: str) -> Any:
    """The ray module, connected: to the instance this process already joined, to a new local one
    ("local"), to the running one ("auto") or to ADDRESS. One KitError line when it cannot."""
    try:
        import ray
    except ImportError:
        raise KitError("--ray: the ray package is not installed (pip install -r requirements.txt)") from None
    if not ray.is_initialized():
        # Ray's C++ client logs each failed try to fd 2: held back, shown only once connected (a failure: one line)
        with tempfile.TemporaryFile() as held, _fds_to(held.fileno(), (2,)):
            try:
                extra = dict(include_dashboard=False) if address == "local" else {}
                ray.init(address=address, logging_level="WARNING", log_to_driver=True, **extra)
                failure = None
            except Exception as exc:  # ConnectionError, ValueError, RuntimeError: ray names the problem
                failure = _error_lines(exc)[0]
            held.seek(0)
            logs = held.read()
        if failure is not None:
            raise KitError(f"--ray {address}: cannot connect ({failure})")
        if logs:
            sys.stderr.write(logs.decode(errors="replace"))
    return ray


def _error_lines(exc: BaseException) -> list[str]:
    """An exception's message as lines (its type's name when it has none)."""
    return str(exc).strip().splitlines() or [type(exc).__name__]


def ray_capacity(ray: Any, stages: list[Stage], address: str) -> dict[str, Any]:
    """The cluster's nodes and totals; KitError naming the first stage that no node could hold."""
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    cpu, gpu = (max((n.get(r, 0.0) for n in nodes), default=0.0) for r in ("CPU", "GPU"))
    for s in stages:
        if s.cpus > cpu or s.gpus > gpu:
            raise KitError(f"stage '{s.name}' asks for {s.cpus} CPUs and {s.gpus:g} GPUs, but the largest node "
                           f"of the Ray cluster ({address}) has {cpu:g} CPUs and {gpu:g} GPUs; lower "
                           f"--train-threads / --train-gpus / --workers")
    return {"address": address, "nodes": len(nodes), "cpus": sum(n.get("CPU", 0.0) for n in nodes),
            "gpus": sum(n.get("GPU", 0.0) for n in nodes)}


class Executor(contextlib.AbstractContextManager):
    """Where run_stages runs stages: has_room (for one more beside those running), start, finished (the stages that
    ended since: stage, seconds, why it failed) and stop (on an error: the stages cut short, with their seconds)."""

    def __exit__(self, *exc: Any) -> None:
        pass

    def has_room(self, s: Stage, running: list[Stage]) -> bool:
        return True

    def finish(self, report: Reproduction) -> None:
        """What the executor adds to the ledger once every stage is done."""


class InProcess(Executor):
    """The executor of `--cores 1`: one stage at a time, in this process (a stage's own error propagates as it is)."""

    def __init__(self) -> None:
        self.ended: list[tuple[Stage, float | None, str | None]] = []
        self.current: tuple[Stage, float] | None = None

    def has_room(self, s: Stage, running: list[Stage]) -> bool:
        return not running

    def start(self, s: Stage) -> None:
        err.rule(s.name)
        self.current = (s, time.perf_counter())
        run_stage(s.kind, s.args)
        self.ended.append((s, time.perf_counter() - self.current[1], None))
        self.current = None

    def finished(self) -> list[tuple[Stage, float | None, str | None]]:
        ended, self.ended = self.ended, []
        return ended

    def stop(self, exc: BaseException) -> list[tuple[Stage, float]]:
        """The stage that raised, with its seconds, to be recorded as not done."""
        return [(self.current[0], time.perf_counter() - self.current[1])] if self.current else []


class ChildProcesses(Executor):
    """The executor of `--cores N`: stages in child processes (StageProcess), as many at once as their CPUs fit the
    cores (one bigger than the machine runs alone), their output in WORK/logs/NAME.log and on a board: in a terminal
    a line per running stage (name, minutes, last output line), elsewhere each output line after its stage's name."""

    def __init__(self, cores: int, files: PipelineFiles):
        self.cores, self.files, self.lines, self.procs, self.live = cores, files, queue.Queue(), [], None
        self.rows: dict[str, list[Any]] = {}  # the board: each running stage's start and last output line

    def __enter__(self) -> "ChildProcesses":
        if err.is_terminal:
            from rich.live import Live
            self.live = Live(self._table(), console=err, refresh_per_second=4, transient=True)
            self.live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def has_room(self, s: Stage, running: list[Stage]) -> bool:
        return sum(min(r.cpus, self.cores) for r in running) + min(s.cpus, self.cores) <= self.cores

    def start(self, s: Stage) -> None:
        self.procs.append(StageProcess(s, self.files.work / "logs" / f"{s.name.replace(' ', '-')}.log", self.lines))
        self.rows[s.name] = [time.perf_counter(), "starting"]
        err.print(f"[started] {s.name}", markup=False)

    def finished(self) -> list[tuple[Stage, float | None, str | None]]:
        self._show_lines(wait_s=0.25)
        ended = []
        for p in [p for p in self.procs if p.proc.poll() is not None]:
            p.reader.join()
            self._show_lines()
            self.procs.remove(p)
            ok = p.proc.returncode == 0
            self.rows.pop(p.stage.name, None)
            err.print(f"[{'finished' if ok else 'FAILED'}] {p.stage.name} in {p.seconds:.1f} s", markup=False)
            why = f" ({p.last or f'exit code {p.proc.returncode}'}); its output: {p.log}"
            ended.append((p.stage, p.seconds, None if ok else why))
        return ended

    def stop(self, exc: BaseException) -> list[tuple[Stage, float]]:
        """Ctrl-C, SIGTERM or a failed stage: the others stop cleanly, keeping what they finished."""
        sig = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM
        for p in self.procs:
            p.stop(sig)
        return [(p.stage, p.seconds) for p in self.procs]

    def _show_lines(self, wait_s: float = 0.0) -> None:
        """Show the stages' output lines queued so far (waiting up to wait_s for the first one)."""
        with contextlib.suppress(queue.Empty):
            name, text = self.lines.get(timeout=wait_s) if wait_s else self.lines.get_nowait()
            while True:
                if name in self.rows:
                    self.rows[name][1] = text
                if self.live is None:
                    err.print(f"[{name}] {text}", markup=False, highlight=False)
                name, text = self.lines.get_nowait()
        if self.live is not None:
            self.live.update(self._table())

    def _table(self) -> Table:
        from rich.text import Text
        table = Table.grid(padding=(0, 2))
        for name, (t0, last) in self.rows.items():
            table.add_row(Text(name, style="bold"), f"{(time.perf_counter() - t0) / 60:4.1f} min", Text(last[-120:]))
        return table


class RayTasks(Executor):
    """The executor of `--ray`: each stage a Ray task on the CPUs and GPUs it declares, started as
    soon as its needs are done (Ray places it); a failed task cancels the rest."""

    def __init__(self, ray: Any, info: dict[str, Any]):
        import vfm as kit  # the kit as an importable module (this may be __main__): tasks go by reference
        self.ray, self.task, self.running = ray, ray.remote(kit.ray_stage_task), {}
        self.info, self.started = info, time.perf_counter()
        pythonpath = os.pathsep.join(filter(None, [str(KIT_DIR), os.environ.get("PYTHONPATH")]))
        self.runtime_env, self.cwd = {"env_vars": {"PYTHONPATH": pythonpath}}, os.getcwd()

    def start(self, s: Stage) -> None:
        options = dict(num_cpus=s.cpus, num_gpus=s.gpus, runtime_env=self.runtime_env)
        ref = self.task.options(**options).remote(s.kind, dataclasses.asdict(s.args), self.cwd)
        self.running[ref] = s
        err.print(f"[ray] started {s.name} ({s.cpus} CPUs, {s.gpus:g} GPUs)", markup=False)

    def finished(self) -> list[tuple[Stage, float | None, str | None]]:
        (ref,), _ = self.ray.wait(list(self.running), num_returns=1)
        s = self.running.pop(ref)
        try:
            seconds = self.ray.get(ref)
        except Exception as exc:
            cause = getattr(exc, "cause", None)  # the task's own exception, when Ray has it
            lines = _error_lines(cause if cause is not None else exc)
            return [(s, None, f" on Ray: {lines[0] if cause is not None else lines[-1]}")]  # (a traceback ends with it)
        err.print(f"[ray] done {s.name} in {seconds:.1f} s", markup=False)
        return [(s, seconds, None)]

    def stop(self, exc: BaseException) -> list[tuple[Stage, float]]:
        """Cancel the tasks still running (Ray keeps no state of theirs to record)."""
        for ref in self.running:
            self.ray.cancel(ref, force=True)
        return []

    def finish(self, report: Reproduction) -> None:
        """The cluster (ray_capacity) and the wall-clock time of the stages on it."""
        report.report["ray"] = {**self.info, "wall_seconds": round(time.perf_counter() - self.started, 2)}


def run_stages(stages: list[Stage], report: Reproduction, executor: Executor) -> None:
    """The one scheduler: start each stage not done once the stages it needs are done and the executor has room for
    it (first in ledger order), and record each in the ledger as it ends. Each stage's files depend only on its
    arguments, so the artifacts are those of a one-at-a-time run whatever the executor. A failed stage stops the
    others (they keep what they finished) and the run, with its error."""
    todo, running = report.pending(stages), []
    with executor:
        try:
            while todo or running:
                for s in report.ready(todo, running):
                    if executor.has_room(s, running):
                        todo.remove(s)
                        running.append(s)
                        executor.start(s)
                ended = executor.finished()
                for s, seconds, failure in ended:  # (seconds None: nothing to record)
                    running.remove(s)
                    if seconds is not None:  # every stage that ended is recorded, done or not
                        report.record(s.name, seconds, failure is None)
                if failed := [(s, failure) for s, _, failure in ended if failure is not None]:
                    raise KitError(f"stage '{failed[0][0].name}' failed{failed[0][1]}; rerun to resume")
        except BaseException as exc:
            for s, seconds in executor.stop(exc):
                report.record(s.name, seconds, False)
            raise
    executor.finish(report)


def stage_executor(ray_address: str | None, stages: list[Stage], cores: int, files: PipelineFiles,
                   train_gpus: float = 0.0) -> tuple[Executor, int | None]:
    """Where stages run: as Ray tasks (the cluster connected and checked before anything is written), in this
    process (cores 1) or in child processes side by side; and the cores a local run keeps busy (None on Ray)."""
    if train_gpus and ray_address is None:
        raise KitError("--train-gpus needs --ray (a local run trains on the config's device)")
    if ray_address is None:
        return (InProcess() if cores == 1 else ChildProcesses(cores, files)), cores
    ray = ray_connect(ray_address)
    return RayTasks(ray, ray_capacity(ray, stages, ray_address)), None


@app.command("reproduce")
def reproduce_cmd(
    config: Path = typer.Option(PROFILE_CONFIG, "--config", "-c", help="profile: configs/cpu.toml or paper.toml"),
    out: Path = typer.Option(Path("artifacts"), "--out", "-o", help="artifacts folder; the default is the "
                             "committed one (a clone's finished ledger: nothing to train; use a fresh folder)"),
    work: Path = typer.Option(Path("runs/reproduce"), "--work", help="training runs (large checkpoints)"),
    seed: int = typer.Option(9, "--seed", "-s", min=0, help="evaluation room seed (the paper's: 9)"),
    episodes: int = typer.Option(200, "--episodes", "-n", min=1, help="evaluation episodes per method"),
    workers: int = WorkersOpt, device: str | None = DeviceOpt,
    updates: int | None = typer.Option(None, "--updates", min=1, help="override total_updates"),
    budget: int | None = BudgetOpt, sets: list[str] = SetOpt,
    ray_address: str | None = typer.Option(None, "--ray", help="run the stages as Ray tasks: ADDRESS of a "
                                           "cluster, 'auto' (the running one) or 'local' (start one here)"),
    train_threads: int | None = typer.Option(None, "--train-threads", min=1,
                                             help="torch threads per training stage (with --ray, the CPUs it asks "
                                                  "for): sets the config's train_threads (so the models' bytes "
                                                  "follow it); default: the profile's"),
    train_gpus: float = typer.Option(0.0, "--train-gpus", min=0.0, help="GPUs per training stage (Ray only)"),
    cores: int = typer.Option(available_cores(), "--cores", min=1,
                              help="cores a local run keeps busy: stages run side by side while their CPUs fit "
                                   "(a training: train_threads, an evaluation: --workers); 1: one at a time, here"),
    methods_opt: str = typer.Option(",".join(METHODS), "--methods",
                                    help="the methods to train and evaluate, comma-separated (a scale point: "
                                         "sam-vfm-sig,sam-vfm,sam), with those OUT's ledger already holds"),
    only: list[int] = typer.Option([], "--train-seed", min=0,
                                   help="only the models of this training seed (repeat): their trainings, gates and "
                                        "evaluations, merged into OUT's folders as one run of all writes them (a "
                                        "point run a few models a session)"),
    allow_code: bool = AllowCodeOpt,
) -> None:
    """From nothing to the paper's tables: train the four learned methods (train_seeds runs each),
    evaluate all six (or those of --methods), write tables, figure, GIFs, training curves and
    report.json. A rerun skips finished stages. Stages run side by side where the cores allow (or
    as Ray tasks with --ray): the same files whatever the parallelism."""
    overrides = {"device": device, "total_updates": updates, "command_budget": budget, "train_threads": train_threads,
                 **parse_sets(sets)}
    cfgs = method_configs(config, overrides, reproduce_methods(methods_opt, out), allow_code)
    files = PipelineFiles(out, work)
    point = reproduce_stages(cfgs, files, seed, episodes, workers, train_gpus)
    stages = point_part(point, set(only)) if only else point
    if ray_address is None and (warning := slow_bf16_warning(c for m, c in cfgs.items() if m in LEARNED_METHODS)):
        err.print(warning, markup=False)
    executor, cores_used = stage_executor(ray_address, stages, cores, files, train_gpus)
    with hold_run_dir(out):
        report = Reproduction(files, config, stages, cores_used, [s.name for s in point])
        run_stages(stages, report, executor)
        report.finish(cfgs)
    print_tables(files, wrote=False)
    out_console.print(f"reproduced in {report.report['wall_seconds']['total'] / 60:.1f} min of wall-clock time "
                      f"({report.total_s / 60:.1f} min of stage time); wrote {out}/")


@app.command("stage", hidden=True)
def stage_cmd(kind: str = typer.Argument(..., help="a stage kind"),
              args: str = typer.Argument(..., help="its arguments, JSON")) -> None:
    """Run one stage of reproduce: what a side-by-side run starts in each child process."""
    if kind not in STAGE_KINDS:
        raise KitError(f"unknown stage kind '{kind}' (choose from: {', '.join(STAGE_KINDS)})")
    try:
        parsed = json.loads(args)
    except json.JSONDecodeError as exc:
        raise KitError(f"stage arguments are not JSON ({exc})") from None
    run_stage(kind, parsed)


# =====================================================================================
# ablate
# =====================================================================================
# In: a learned method, a variant of its settings (--set fields, a label), a profile. Out: OUT/models/LABEL-tK.pt and
# OUT/training/LABEL-tK/ per training seed (trained, validated and chosen as the shipped models are), OUT/gate/LABEL-
# seedS/ (the gate's rooms, the evaluation), OUT/compare.md (the variant against a base on the rooms both played) and
# the ledger OUT/report.json: reproduce's stages, scheduler and executors, so a rerun resumes after a kill -9.

SHIPPED_ARTIFACTS = KIT_DIR / "artifacts"  # the committed run, whose records are an ablation's default base


@dataclass(frozen=True)
class CompareArgs:
    """The comparison stage's arguments: the variant's records (a) against the base's (b), the metrics, the file."""

    a: list[str]
    b: list[str]
    keys: list[str]
    out: str


def _run_compare(a: CompareArgs) -> None:
    """compare of a against b on the rooms both played, written to a.out (and shown)."""
    ra, rb = one_method_records([Path(p) for p in a.a]), one_method_records([Path(p) for p in a.b])
    both = {r["episode"] for r in ra} & {r["episode"] for r in rb}
    ra, rb = on_rooms(ra, rb, both or {-1})
    seeds = {r["seed"] for r in ra}
    lines = [f"# {row_name(ra[0])} against {row_name(rb[0])}", "",
             f"On rooms {min(both)}-{max(both)} of seed {', '.join(map(str, seeds))}, the rooms both played "
             f"({len(both)}); base: {', '.join(a.b)}.", "", *comparison_lines(ra, rb, a.keys)]
    atomic_write_text(Path(a.out), "\n".join(lines) + "\n")
    out_console.print("\n".join(lines), markup=False, highlight=False)


STAGE_KINDS["compare"] = StageKind(_run_compare, CompareArgs, "outputs", gathers=True)


def ablate_stages(cfg: Config, files: PipelineFiles, workers: int, base: list[Path], keys: list[str],
                  seed: int | None = None, episodes: int = 0) -> list[Stage]:
    """The variant's trainings (train_seeds of them), its gate (a finding, not a stop: alarm_only), with --seed its
    evaluation on rooms 0..episodes-1 of that seed after the gate, and the comparison of what it played last."""
    cfgs = {cfg.method: cfg}
    trains = train_stages(cfgs, files, 0.0)
    chosen = {cfg.method: [Path(s.args.model) for s in trains]}
    gates = gate_stages(cfgs, files, workers, chosen, alarm_only=True)
    evals = [] if seed is None else [dataclasses.replace(s, needs=s.needs + tuple(g.name for g in gates))
                                     for s in eval_stages(cfgs, files, seed, episodes, workers, chosen)]
    played = (evals or gates)[-1]
    args = CompareArgs(a=[played.args.run_dir], b=[str(p) for p in base], keys=keys, out=str(files.root / "compare.md"))
    return trains + gates + evals + [Stage("compare", "compare", args, (played.name,))]


def ablate_config(config: Path, method: str, label: str, overrides: dict[str, Any], allow_code: bool) -> Config:
    """The variant's config: the profile, the overrides and its label; KitError for a method that learns nothing, a
    label of its own method, or no gate to evaluate it on."""
    if method not in LEARNED_METHODS:
        raise KitError(f"ablate trains a learned method ({', '.join(LEARNED_METHODS)}); evaluate a variant of "
                       f"{method} with `vfm.py eval -m {method} --set ... --set label=...`")
    cfg = load_config(config, method, {**overrides, "label": label}, allow_code=allow_code)
    if cfg.label == method:
        raise KitError(f"--label {label}: an ablation of {method} needs a label of its own (its records sit beside "
                       "the method's in tables and compare)")
    return cfg


@app.command("ablate")
def ablate_cmd(
    method: str = MethodOpt,
    label: str = typer.Option(..., "--label", help="the records' name of the variant (not a method's)"),
    sets: list[str] = SetOpt, out: Path = RunDirOpt,
    config: Path = typer.Option(PROFILE_CONFIG, "--config", "-c", help="the profile the variant changes (default: "
                                "the shipped models')"),
    base: list[Path] = typer.Option([], "--base", help="the records to compare against (repeat; default: the shipped "
                                    "models' of METHOD on the same rooms, artifacts/gate/METHOD-seed1)"),
    train_seed: int | None = typer.Option(None, "--train-seed", min=0, help="training seed of the first run (network "
                                          "init, replay, exploration, rooms); the profile's train_seeds runs"),
    updates: int | None = typer.Option(None, "--updates", min=1, help="override total_updates"),
    seed: int | None = typer.Option(None, "--seed", "-s", min=0, help="room seed: also evaluate every model on "
                                    "rooms 0..N-1 of it after its gate, compared with artifacts/METHOD-seedS"),
    episodes: int = typer.Option(200, "--episodes", "-n", min=1, help="episodes per model with --seed"),
    test_seed: bool = typer.Option(False, "--test-seed", help=f"allow --seed {TEST_SEED}: the paper's test rooms, "
                                   "for a variant whose every choice is made, evaluated once"),
    keys: list[str] = KeysOpt, workers: int = WorkersOpt, allow_code: bool = AllowCodeOpt,
    cores: int = typer.Option(available_cores(), "--cores", min=1, help="cores a local run keeps busy: stages run "
                              "side by side while their CPUs fit; 1: one at a time, here"),
) -> None:
    """Train, validate, choose and gate train_seeds runs of a variant of METHOD (--set fields, --label), exactly as
    the shipped models are, then compare it against a base on the rooms both played: one folder, resumable."""
    if seed == TEST_SEED and not test_seed:
        raise KitError(f"--seed {TEST_SEED}: the paper's test rooms are not for tuning; judge a variant on its gate "
                       f"(seed 1's rooms), and add --test-seed only to evaluate one whose every choice is made, once")
    cfg = ablate_config(config, method, label, {"total_updates": updates, "train_seed": train_seed,
                                                **parse_sets(sets)}, allow_code)
    if not cfg.gate_episodes and seed is None:
        raise KitError("gate_episodes = 0 and no --seed: nothing would evaluate the variant")
    shipped = PipelineFiles(SHIPPED_ARTIFACTS)
    base = base or [(shipped.gate(method, cfg.select_seed) if seed is None else shipped.evaluation(method, seed)).root]
    for b in base:
        records_path(b)  # (a missing base is said before anything trains)
    files = PipelineFiles(out, out / "work")
    stages = ablate_stages(cfg, files, workers, base, keys, seed, episodes)
    with hold_run_dir(out):
        report = Reproduction(files, config, stages, cores)
        run_stages(stages, report, stage_executor(None, stages, cores, files)[0])
        report.finish({method: cfg})
    out_console.print(f"ablated {cfg.label} in {report.report['wall_seconds']['total'] / 60:.1f} min of wall-clock "
                      f"time; wrote {out}/ ({files.root / 'compare.md'})")


# =====================================================================================
# shifted worlds
# =====================================================================================
# In: a finished run's models and configs. Out: their evaluations in the named shifted worlds
# (SHIFTS), shifts.md, shifts.csv and a figure.

BASE_WORLD = "base"  # the column of the profile's own world in the shifted-world tables


def shift_cells(records: list[dict[str, Any]]) -> dict[str, Any]:
    """One method in one world: each metric's mean with its 95% interval over runs and rooms, the
    failures and the longest stuck run."""
    return {"n": len(records), "failures": count_failures(records), "stuck": run_summary(records, "stuck"),
            **{key: metric_summary(score_matrix(records, key)[0]) for key in HEADLINE_KEYS}}


def shift_methods(cells: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """The rows of the shifted-world tables: every method some world holds, in the tables' order."""
    return [m for m in METHODS if any(m in by_method for by_method in cells.values())]


def shift_markdown(cells: dict[str, dict[str, dict[str, Any]]], worlds: list[str], note: str) -> str:
    """One table per metric: methods as rows, the base world and each shift as columns."""
    methods = shift_methods(cells)

    def table(title: str, cell: Callable[[dict[str, Any]], str]) -> list[str]:
        rows = ([m.upper(), *(cell(cells[w][m]) if m in cells[w] else "-" for w in worlds)] for m in methods)
        return [f"## {title}", "", *md_table(["method", *worlds], rows), ""]

    out = ["# Shifted worlds", "", note, ""]
    for key in HEADLINE_KEYS:
        out += table(METRIC_TABLE[key].title, lambda c, key=key, d=METRIC_TABLE[key].digits:
                     f"{_fmt(c[key]['mean'], d)} [{_fmt(c[key]['low'], d)}, {_fmt(c[key]['high'], d)}]")
    out += table("Failures (command budget reached)", lambda c: f"{c['failures']} / {c['n']}")
    out += table("Longest stuck run (commands in a row that went nowhere)", lambda c: str(longest(c["stuck"])))
    return "\n".join(out)


def shift_csv(cells: dict[str, dict[str, dict[str, Any]]], worlds: list[str]) -> str:
    """Every cell of the shifted-world tables, one line per world and method."""
    lines = ["world,method,n,failures,stuck_longest," + ",".join(f"{k},{k}_low,{k}_high" for k in HEADLINE_KEYS)]
    for w in worlds:
        for m, c in cells[w].items():
            nums = ",".join(f"{c[k]['mean']:.6g},{c[k]['low']:.6g},{c[k]['high']:.6g}" for k in HEADLINE_KEYS)
            lines.append(f"{w},{m},{c['n']},{c['failures']},{longest(c['stuck'])},{nums}")
    return "\n".join(lines) + "\n"


def plot_shifts(cells: dict[str, dict[str, dict[str, Any]]], worlds: list[str], out: Path) -> None:
    """One panel per metric: each method's mean and 95% interval in the base world and every shift."""
    panels = [(k, METRIC_TABLE[k].panel) for k in HEADLINE_KEYS] + [("failures", "failed episodes (%)"),
                                                             ("stuck", "longest stuck run (commands)")]
    fig, axes = subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2))
    methods, x = shift_methods(cells), np.arange(len(worlds), dtype=float)
    for j, m in enumerate(methods):
        dx = (j - (len(methods) - 1) / 2) * 0.08
        have = [i for i, w in enumerate(worlds) if m in cells[w]]
        for ax, (key, title) in zip(axes, panels):
            if key in ("failures", "stuck"):
                y = [100 * cells[worlds[i]][m]["failures"] / cells[worlds[i]][m]["n"] if key == "failures"
                     else longest(cells[worlds[i]][m]["stuck"]) for i in have]
                ax.plot(x[have] + dx, y, "o-", ms=4, label=m.upper())
            else:
                c = [cells[worlds[i]][m][key] for i in have]
                y = np.array([v["mean"] for v in c])
                bars = np.array([[v["mean"] - v["low"] for v in c], [v["high"] - v["mean"] for v in c]])
                ax.errorbar(x[have] + dx, y, yerr=bars, fmt="o-", ms=4, capsize=2, label=m.upper())
            ax.set(title=title, xticks=x, xticklabels=worlds)
            ax.tick_params(axis="x", labelrotation=30)
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Shifted worlds: mean and 95% interval over training runs and rooms (the same rooms in every world)")
    save_figure(fig, out)


def run_models(run: EvalRun) -> list[Path]:
    """The model files a finished evaluation run played (its source.json), each checked by its SHA-256."""
    try:
        models = json.loads(run.source.read_text())["models"]
    except (OSError, ValueError, KeyError, TypeError):
        raise KitError(f"{run.source} is missing or not a source.json written by eval") from None
    paths = []
    for m in (m for m in models if m.get("checkpoint")):
        path = p if (p := Path(m["checkpoint"])).is_file() or p.is_absolute() else KIT_DIR / p
        if not path.is_file() or file_digest(path) != m.get("sha256"):
            raise KitError(f"{run.root}: its model {m['checkpoint']} is missing or no longer the file it played "
                           "(SHA-256 differs)")
        paths.append(path)
    return paths


def base_world(runs: dict[str, EvalRun], episodes: int) -> dict[str, list[dict[str, Any]]]:
    """Rooms 0..episodes-1 of each method's finished run: the base world's column."""
    worlds = {}
    for m, run in runs.items():
        recs = [r for r in parse_records(run.records) if r["episode"] < episodes]
        if not (per_run := by_training_run(recs)) or any(len(rs) != episodes for rs in per_run.values()):
            raise KitError(f"{run.records} does not hold rooms 0-{episodes - 1} of every model")
        worlds[m] = recs
    return worlds


@app.command("shifts")
def shifts_cmd(
    base: Path = typer.Option(Path("artifacts"), "--from", help="folder of a finished run's METHOD-seedS/ evaluations"),
    out: Path = typer.Option(Path("artifacts/shifts"), "--out", "-o",
                             help="folder for SHIFT/METHOD/ runs and the tables; the default is the committed one"),
    names: list[str] = typer.Option([], "--shift", help=f"a shifted world (repeat; default all: {', '.join(SHIFTS)})"),
    episodes: int = typer.Option(50, "--episodes", "-n", min=1, help="episodes per method and world: rooms 0..N-1"),
    seed: int = typer.Option(TEST_SEED, "--seed", "-s", min=0, help="room seed of the finished run"),
    workers: int = WorkersOpt, allow_code: bool = AllowCodeOpt,
) -> None:
    """Play every method of a finished run (its models, its config) in shifted worlds on the same rooms;
    one table per metric (the base world and each shift) and a figure. Rerun to resume."""
    names = names or list(SHIFTS)
    for name in names:
        shift_values(name, Config())  # an unknown name is refused before anything runs
    runs = {m: run for m in METHODS if (run := Artifacts(base).evaluation(m, seed)).config.is_file()}
    if not runs:
        raise KitError(f"{base} holds no finished METHOD-seed{seed}/ evaluation")
    worlds = {BASE_WORLD: base_world(runs, episodes)}
    plans = {(name, m): (load_config(run.config, m, {"shift": name}, True, allow_code), run_models(run))
             for name in names for m, run in runs.items()}  # every config and model checked before any episode
    for (name, m), (cfg, models) in plans.items():
        records = _evaluate_with_progress(model_factories(cfg, models), seed, episodes, out / name / m, workers)
        worlds.setdefault(name, {})[m] = records
    note = (f"Rooms 0-{episodes - 1} of seed {seed} in every world; the base world is those rooms of "
            f"{base}/METHOD-seed{seed}/, each shift the same models and configs with SHIFTS[name] over them (the "
            "command budget scaled by the room's area). Mean [95% bootstrap interval over training runs and rooms].")
    with hold_run_dir(out):  # the cells of {world: {method: records}}, the base world first
        cells = {w: {m: shift_cells(recs) for m, recs in by_method.items()} for w, by_method in worlds.items()}
        make_dir(out)
        atomic_write_text(out / "shifts.md", shift_markdown(cells, list(cells), note))
        atomic_write_text(out / "shifts.csv", shift_csv(cells, list(cells)))
        plot_shifts(cells, list(cells), out / "shifts.png")
    out_console.print((out / "shifts.md").read_text(), markup=False, highlight=False)
    out_console.print(f"wrote {out / 'shifts.md'}, {out / 'shifts.csv'}, {out / 'shifts.png'}")


# =====================================================================================
# scale study
# =====================================================================================
# In: scale points (folders a reproduce wrote). Out: claims 1-2 at each point against its training
# compute (FLOPs per update x updates), scale.md, scale.csv and a figure (the design: artifacts/README.md).

SCALE_METHODS = ("sam-vfm-sig", "sam-vfm", "sam")  # the methods of claims 1 and 2
SCALE_PAIRS = (("sam-vfm-sig", "sam-vfm"), ("sam-vfm-sig", "sam"), ("sam-vfm", "sam"))
SCALE_BASELINES = ("rand", "frontier")  # independent of the network: the base point's records serve every point
SCALE_POINTS = ("S0=artifacts", "S1=artifacts/scale/S1", "S2=artifacts/scale/S2")


@dataclass
class ScalePoint:
    """One scale point: a reproduce folder's seed-9 evaluations of SCALE_METHODS and what its training cost."""
    name: str
    folder: Path
    records: dict[str, list[dict[str, Any]]]  # method -> seed-9 records (the methods it holds)
    missing: list[str]  # SCALE_METHODS it does not hold yet
    baselines: dict[str, list[dict[str, Any]]]  # SCALE_BASELINES' seed-9 records it holds
    train_cfg: Config | None  # the first training run's resolved config
    report: dict[str, Any]  # its report.json ({} where there is none)


def parse_point(text: str) -> tuple[str, Path]:
    """--point NAME=DIR."""
    name, sep, folder = text.partition("=")
    if not sep or not name.strip() or not folder.strip():
        raise KitError(f"--point '{text}' is not NAME=DIR (e.g. S1=artifacts/scale/S1)")
    return name.strip(), Path(folder.strip())


def load_point(name: str, folder: Path, seed: int, allow_code: bool = False) -> ScalePoint:
    """A point's records, its first training config and its ledger; a method whose evaluation is not
    there or not finished yet is missing (a half-played run is not a result). Finished: by the ledger of
    a reproduce into the folder; in a folder without one (a paper-tables output, eval runs laid out by
    hand), an evaluation whose summary.json, written once evaluate has played every room, counts all
    its records (an evaluation stopped, or extended and stopped, has none or an older one)."""
    report = read_ledger(folder) or {}
    stages, files = report.get("stages", {}), Artifacts(folder)

    def finished(m: str) -> list[dict[str, Any]] | None:
        """The method's records when its evaluation is finished, else None."""
        run, entry = files.evaluation(m, seed), stages.get(eval_stage_name(m), {})
        if not run.records.is_file() or (stages and not entry.get("done") and not entry.get("seeds")):
            return None  # (a point run some models at a time: each merged model's records are whole)
        recs = parse_records(run.records)
        if stages:
            return recs
        try:
            summary = json.loads(run.summary.read_text()) if run.summary.is_file() else {}
        except json.JSONDecodeError:
            raise KitError(f"{run.summary} is damaged; rerun its eval (it resumes) to write it again") from None
        return recs if summary.get("episodes") == len(recs) else None

    played = {m: recs for m in (*SCALE_BASELINES, *SCALE_METHODS) if (recs := finished(m)) is not None}
    baselines, records = ({m: played[m] for m in group if m in played} for group in (SCALE_BASELINES, SCALE_METHODS))
    cfg = None
    if records:  # the training records of its first method's first model
        m = next(iter(records))
        k = next(iter(by_training_run(records[m])))
        cfg = load_config(files.training(files.model(m, k)).config, m, run_config=True, allow_code=allow_code)
    return ScalePoint(name, folder, records, [m for m in SCALE_METHODS if m not in records], baselines, cfg, report)


def config_changes(cfg: Config, base: Config) -> list[str]:
    """The design fields in which a point's training config differs from the base point's."""
    a, b = dataclasses.asdict(base), dataclasses.asdict(cfg)
    same = fields_of("name", "run", "pipeline")  # not what a point changes
    return [f"{k} {a[k]} -> {b[k]}" for k in a if a[k] != b[k] and k not in same]


def scale_comparisons(p: ScalePoint) -> dict[tuple[str, str, str], dict[str, Any]]:
    """The paired comparisons of claims 1-2 at one point, for the pairs it holds both methods of."""
    return {(a, b, k): compare(p.records[a], p.records[b], k) for a, b in SCALE_PAIRS
            if a in p.records and b in p.records for k in HEADLINE_KEYS}


def _point_time(report: dict[str, Any]) -> str:
    wall, stage = report.get("wall_seconds", {}).get("total"), report.get("total_seconds")
    if wall is not None:
        return f"{wall / 60:.1f} min" + (f" ({stage / 60:.1f} min of stage time)" if stage is not None else "")
    return "-" if stage is None else f"{stage / 60:.1f} min of stage time (no wall clock recorded)"


def _points_table(points: list[ScalePoint], shares: dict[str, float], flops: dict[str, float]) -> list[str]:
    base, rows = points[0], []
    for p in points:
        if p.train_cfg is None:
            rows.append([p.name, f"`{p.folder}`", "not run yet", *["-"] * 6])
            continue
        changes = "; ".join(config_changes(p.train_cfg, base.train_cfg)) or "-"
        changes += f" (not evaluated yet: {', '.join(p.missing)})" if p.missing else ""
        runs = sorted({len(by_training_run(r)) for r in p.records.values()})
        rooms = sorted({len(rs) for r in p.records.values() for rs in by_training_run(r).values()})
        of = p.train_cfg.train_seeds  # (a point still running shows how far it is)
        rows.append([p.name, f"`{p.folder}`", changes, f"{flops[p.name] / 1e9:.1f}", p.train_cfg.total_updates,
                     f"1/{1 / x:,.0f}" if (x := shares[p.name]) < 1 else f"{x:.2f}x",
                     "/".join(str(n) if n == of else f"{n} of {of}" for n in runs),
                     "/".join(map(str, rooms)), _point_time(p.report)])
    return md_table(["point", "folder", f"changes from {base.name}", "GFLOP per update", "updates",
                     "training compute, share of the paper's", "runs per method", "rooms per run", "time"], rows)


def _health_table(points: list[ScalePoint]) -> list[str]:
    """Every training run of the points: its shipped model's health and seed-1 validation (selected.json) and the
    final gate's verdict on it (where it has one), with the rooms it played (gates differ)."""
    rows = []
    for p in (p for p in points if p.train_cfg is not None):
        files = PipelineFiles(p.folder)
        for m, recs in p.records.items():
            gate = files.gate(m, p.train_cfg.select_seed)
            gates = {g["train_seed"]: g for g in json.loads(gate.gate.read_text())} if gate.gate.is_file() else {}
            played = by_training_run(parse_records(gate.records)) if gates else {}
            for k in (k for k in by_training_run(recs) if k is not None):
                chosen, g = files.training(files.model(m, k)).selected, gates.get(k)
                s = json.loads(chosen.read_text()) if chosen.is_file() else {}
                rooms = [r["episode"] for r in played.get(k, [])]
                cells = ([f"{g['rooms']} ({min(rooms)}-{max(rooms)})", g["failures"], longest(g["stuck"]),
                          f"{g['plateau']:.4f}", "yes" if g["passed"] else "NO"] if g else ["-"] * 4 + ["no gate run"])
                rows.append([p.name, f"{m}-t{k}", f"{s.get('updates', '-')} updates", s.get("healthy", "-"),
                             _fmt(s.get("q_spread"), 3), _fmt(s.get("plateau"), 4), *cells])
    return md_table(["point", "run", "model", "healthy", "Q spread", "plateau share", "gate rooms", "gate failures",
                     "gate longest stuck", "gate plateau", "gate passed"], rows)


def scale_markdown(points: list[ScalePoint], shares: dict[str, float], flops: dict[str, float],
                   comps: dict[str, dict[tuple[str, str, str], dict[str, Any]]], note: str) -> str:
    """The scale study's tables: the points, the paired comparisons of claims 1-2 at each, every
    method at each, and every training run's health and gate."""
    base, names = points[0], [p.name for p in points]
    out = ["# Scale study: claims 1 and 2 at more training compute", "", note, "", "## Points", "",
           *_points_table(points, shares, flops), "", "## Paired comparisons on the same rooms", "",
           "A - B: the difference of the means [95% paired bootstrap interval over runs and rooms], and the verdict "
           "on \"A is better than B\" (GRER: lower is better; CE, PE: higher).", ""]
    out += md_table(["comparison", *names], ([f"{METRIC_TABLE[key].name}: {a.upper()} - {b.upper()}", *(
        f"{c['diff']:+.{d}f} [{c['low']:+.{d}f}, {c['high']:+.{d}f}] {c['verdict']}"
        + ROOMS_ONLY * rooms_only(c)
        if (c := comps[n].get((a, b, key))) else "-" for n in names)]
        for key in HEADLINE_KEYS for d in [METRIC_TABLE[key].digits] for a, b in SCALE_PAIRS))
    out += ["", ROOMS_ONLY_NOTE] * any(rooms_only(c) for n in names for c in comps[n].values())
    out += ["", "## Each method: mean [95% interval] over training runs and rooms", ""]
    rows = [(p.name, m, recs) for p in points for m, recs in p.records.items()]
    rows += [(f"{base.name} (every point)", m, recs) for m, recs in base.baselines.items()]
    out += md_table(["point", "method", "runs", "N", "GRER", "CE", "PE (tables)", "failures", "longest stuck run"],
                    ([name, m.upper(), len(by_training_run(recs)), c["n"],
                      *(f"{_fmt(c[k]['mean'], d)} {_ci(c[k], d)}" for k in HEADLINE_KEYS
                        for d in [METRIC_TABLE[k].digits]), c["failures"], longest(c["stuck"])]
                     for name, m, recs in rows for c in [shift_cells(recs)]))
    out += ["", "## Each training run: its shipped model's health, and the final gate on seed 1", "",
            *_health_table(points)]
    return "\n".join(out) + "\n"


def scale_csv(points: list[ScalePoint], shares: dict[str, float],
              comps: dict[str, dict[tuple[str, str, str], dict[str, Any]]]) -> str:
    """Every paired comparison of the study, one line per point, pair and metric."""
    lines = [f"{p.name},{shares[p.name]:.6g},{a},{b},{key},{c['runs']},{c['diff']:.6g},{c['low']:.6g},{c['high']:.6g},"
             f"{c['p_better']:.4f},{c['verdict']}" for p in points for (a, b, key), c in comps[p.name].items()]
    return "\n".join(["point,compute_share,a,b,metric,runs,diff,low,high,p_better,verdict", *lines]) + "\n"


def point_label(name: str, comps: dict[tuple[str, str, str], dict[str, Any]]) -> str:
    """A point's name on the plot, "(1 run)" beside it while it has one training run a method (drawn hollow)."""
    return name + " (1 run)" * any(map(rooms_only, comps.values()))


def plot_scale(points: list[ScalePoint], shares: dict[str, float],
               comps: dict[str, dict[tuple[str, str, str], dict[str, Any]]], out: Path) -> None:
    """claims-vs-scale.png: per metric, each pair's paired difference with its 95% interval at every
    point, against the point's training compute as a share of the paper's (log scale)."""
    fig, axes = subplots(1, len(HEADLINE_KEYS), figsize=(5.2 * len(HEADLINE_KEYS), 4.4))
    done = [p for p in points if comps[p.name]]
    for ax, key in zip(axes, HEADLINE_KEYS):
        label, better = METRIC_TABLE[key].name, "below" if METRIC_TABLE[key].lower_is_better else "above"
        for j, (a, b) in enumerate(SCALE_PAIRS):
            have = sorted((p for p in done if (a, b, key) in comps[p.name]), key=lambda p: shares[p.name])
            c = [comps[p.name][(a, b, key)] for p in have]
            x = np.array([shares[p.name] for p in have]) * 10 ** ((j - 1) * 0.05)  # side by side, not on top
            y = np.array([v["diff"] for v in c])
            bars = np.array([[v["diff"] - v["low"] for v in c], [v["high"] - v["diff"] for v in c]]).reshape(2, -1)
            line = ax.errorbar(x, y, yerr=bars, fmt="o-", ms=4, capsize=3, label=f"{a.upper()} - {b.upper()}")
            one = np.array([rooms_only(v) for v in c], bool)  # hollow: not to be read as claims
            ax.plot(x[one], y[one], "o", ms=7, mew=1.5, mfc="white", mec=line.lines[0].get_color(), zorder=3)
        for p in done:  # the point's name at the top of the panel, over its x
            ax.annotate(point_label(p.name, comps[p.name]), (shares[p.name], 1.0), xycoords=("data", "axes fraction"),
                        xytext=(0, -4), textcoords="offset points", ha="center", va="top", fontsize=8)
        ax.axhline(0, color="k", lw=0.8)
        ax.axvline(1.0, color="k", lw=0.8, ls=":")  # the paper's training compute: how far the study still is
        ax.set(xscale="log", xlim=(min(shares.values()) / 3, 3.0), title=f"{label}: A - B ({better} 0: A better)",
               xlabel="training compute, share of the paper's (dotted: the paper's)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Claims 1-2 against training compute: paired difference and 95% interval over runs and rooms "
                 "(hollow: one run a method so far, an interval over rooms only)")
    save_figure(fig, out)


@app.command("scale")
def scale_cmd(
    points: list[str] = typer.Option(list(SCALE_POINTS), "--point", "-p",
                                     help="NAME=DIR: a point's reproduce folder (repeat; the first is the base)"),
    seed: int = typer.Option(TEST_SEED, "--seed", "-s", min=0, help="room seed of the points' evaluations"),
    out: Path = typer.Option(Path("artifacts/scale"), "--out", "-o", help="folder for the study's tables and figure; "
                             "the default is the committed one"),
    paper: Path = typer.Option(CONFIG_DIR / "paper.toml", "--paper-profile",
                               help="the profile whose training compute is 1"),
    allow_code: bool = AllowCodeOpt,
) -> None:
    """The scale study's tables and figure: claims 1-2 (the paired comparisons of SAM-VFM-SIG, SAM-VFM
    and SAM) at each point, against its training compute as a share of the paper's."""
    parsed = [parse_point(t) for t in points]
    if len({n for n, _ in parsed}) != len(parsed):
        raise KitError("--point: two points share a name")
    loaded = [load_point(n, f, seed, allow_code) for n, f in parsed]
    if loaded[0].train_cfg is None:
        raise KitError(f"the base point {loaded[0].folder} holds no {'/'.join(SCALE_METHODS)}-seed{seed}/ evaluation")
    note = (f"The design was fixed before any run (artifacts/README.md): each point changes one axis of the base "
            f"point's profile; every point is reported. Rooms: seed {seed}. RAND and FRONTIER do not depend on the "
            f"network: the base point's records stand for every point.")
    with hold_run_dir(out):
        paper_cfg = load_config(paper, SCALE_METHODS[0])
        flops = {p.name: update_flops(p.train_cfg) for p in loaded if p.train_cfg is not None}
        paper_flops = update_flops(paper_cfg)
        shares = {p.name: flops[p.name] * p.train_cfg.total_updates / (paper_flops * paper_cfg.total_updates)
                  for p in loaded if p.name in flops}
        comps = {p.name: scale_comparisons(p) for p in loaded}
        note += (f" Training compute: FLOPs per update (torch's FLOP counter, 2 per multiply-add) x updates; the "
                 f"paper's profile: {paper_flops / 1e12:.2f} TFLOP per update x {paper_cfg.total_updates} updates.")
        make_dir(out)
        atomic_write_text(out / "scale.md", scale_markdown(loaded, shares, flops, comps, note))
        atomic_write_text(out / "scale.csv", scale_csv(loaded, shares, comps))
        plot_scale(loaded, shares, comps, out / "claims-vs-scale.png")
    out_console.print((out / "scale.md").read_text(), markup=False, highlight=False)
    out_console.print(f"wrote {out / 'scale.md'}, {out / 'scale.csv'}, {out / 'claims-vs-scale.png'}")


# =====================================================================================
# benchmark
# =====================================================================================
# In: a profile. Out: env-step, update and training-step timings (one run alone and runs side by side),
# FLOPs per update against this core's GEMM rate; the bench command.


def bench_env(cfg: Config, steps: int, seed: int = 0) -> dict[str, float]:
    """Median step and reset times of the env under the random policy, in one process."""
    with contextlib.closing(VfmEnv(cfg)) as env:
        rng, step_s, reset_s, scans, n_steps, episode = np.random.default_rng(seed), [], [], 0, 0, 0
        while n_steps < steps:
            t = time.perf_counter()
            env.reset(seed=seed, options={"episode": episode})
            reset_s.append(time.perf_counter() - t)
            done = False
            while not done and n_steps < steps:
                action = random_policy(env, rng)
                t = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(action)
                step_s.append(time.perf_counter() - t)
                done = terminated or truncated
                n_steps += 1
            scans += env.maps.scans - 1  # the reset's own scan belongs to no step
            episode += 1
    return {"step_ms": 1e3 * float(np.median(step_s)), "reset_ms": 1e3 * float(np.median(reset_s)),
            "scans_per_step": scans / max(n_steps, 1), "steps": n_steps, "episodes": episode}


def bench_update(cfg: Config, repeats: int) -> float:
    """Median seconds of one double-DQN update (batch and train_threads from the config) after a warm-up update."""
    learner, replay = Learner(cfg, pick_device(cfg.device)), fill_replay(cfg, max(2 * cfg.batch_size, 64), room_seed=0)
    rng, times = np.random.default_rng(0), []
    with torch_threads(cfg.train_threads):
        for _ in range(repeats + 1):
            idx = replay.sample(rng, cfg.batch_size)
            t = time.perf_counter()
            learner.update(replay, idx)
            times.append(time.perf_counter() - t)
    return float(np.median(times[1:]))


def update_flops(cfg: Config) -> float:
    """FLOPs of one double-DQN update at the config's network and batch size, as torch's FLOP counter
    counts them (2 per multiply-add of the convolutions and matmuls, forward and backward). Counted
    on a one-transition update in fp32 and scaled by batch_size: every counted op is linear in the
    batch and its count does not depend on the precision, so a paper-size update costs seconds."""
    from torch.utils.flop_counter import FlopCounterMode
    one = dataclasses.replace(cfg, batch_size=1, precision="fp32", device="cpu", replay_size=8)
    learner, replay = Learner(one, torch.device("cpu")), fill_replay(one, 2, room_seed=0)
    with torch_threads(cfg.train_threads), FlopCounterMode(display=False) as counter:
        learner.update(replay, np.array([0]))
    return float(counter.get_total_flops() * cfg.batch_size)


BENCH_WARMUP_UPDATES = 3  # first updates (allocation, kernel choice) are not steady state


def bench_train_step(cfg: Config, steps: int, ready: Callable[[], Any] = lambda: None) -> float:
    """Median wall time of a profile's steady-state training step: train() itself (act at the final epsilon, env
    step, store, sample, update, its share of target syncs and health logging), timed between loop iterations in a
    scratch run folder. `ready` runs once, just before the timed steps (runs side by side wait there for each other)."""
    cfg = dataclasses.replace(cfg, learning_starts=max(2 * cfg.batch_size, 64), eps_steps=1,
                              total_updates=steps + BENCH_WARMUP_UPDATES + 1)
    times, last = [], [time.perf_counter()]  # the timed steps' seconds; when the last iteration ended

    def tick(updates: int) -> bool:  # train() calls this once per loop iteration
        if updates == BENCH_WARMUP_UPDATES and not times:
            ready()
        now = time.perf_counter()
        if updates > BENCH_WARMUP_UPDATES:
            times.append(now - last[0])
        last[0] = now
        return len(times) >= steps  # stop before the run finishes: no model selection

    with tempfile.TemporaryDirectory(prefix="vfm-bench-") as tmp:
        train(cfg, Path(tmp) / "run", stop=tick)
    return float(np.median(times))


def _bench_train_worker(cfg: Config, steps: int, barrier: Any, results: Any) -> None:
    results.put(bench_train_step(cfg, steps, barrier.wait))


def bench_train_side_by_side(cfg: Config, steps: int, runs: int) -> list[float]:
    """bench_train_step of `runs` trainings of a profile at once, one process each, their timed
    steps started together (what reproduce's training slots do): each run's median seconds."""
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(runs), ctx.Queue()
    procs = [ctx.Process(target=_bench_train_worker, args=(cfg, steps, barrier, results)) for _ in range(runs)]
    for p in procs:
        p.start()
    medians: list[float] = []
    try:
        while len(medians) < runs:
            try:
                medians.append(results.get(timeout=1.0))
            except queue.Empty:
                if any(p.exitcode not in (None, 0) for p in procs):
                    raise KitError("bench: a training run side by side failed") from None
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
    return sorted(medians)


def gemm_gflops(dtype: torch.dtype, threads: int, n: int = 1024, repeats: int = 5) -> float:
    """The core's own rate, to hold an update's GFLOPS against: GFLOPS (2 per multiply-add) of an n x n x n matrix
    product in `dtype` on `threads` torch threads, median of `repeats` after a warm-up."""
    gen = torch.Generator().manual_seed(0)
    a, b = (torch.randn(n, n, generator=gen).to(dtype) for _ in range(2))
    times = []
    with torch_threads(threads):
        for _ in range(repeats + 1):
            t = time.perf_counter()
            torch.mm(a, b)
            times.append(time.perf_counter() - t)
    return 2 * n ** 3 / float(np.median(times[1:])) / 1e9


def bench_networks(cpu_cfg: Config, paper: Config | None, updates: int, slots: int,
                   env_step_ms: float) -> dict[str, Any]:
    """bench's network timings: the cpu profile's update (and its GFLOPS, update_flops / time, beside the machine's
    fp32 GEMM rate on the same threads, and the bf16 one where bf16 is native), its training step alone and `slots`
    runs side by side (what reproduce runs), the predicted run length, and (paper given) the paper network's
    update, seconds each on one thread."""
    update_s = bench_update(cpu_cfg, 5 * updates)
    gflops = update_flops(cpu_cfg) / update_s / 1e9
    fp32 = gemm_gflops(torch.float32, cpu_cfg.train_threads)
    bf16 = gemm_gflops(torch.bfloat16, cpu_cfg.train_threads) if cpu_bf16_native() else None
    own = bf16 if cpu_cfg.precision == "bf16" else fp32
    result: dict[str, Any] = {"update_s_cpu": round(update_s, 4), "update_gflops_cpu": round(gflops, 1),
                              "gemm_fp32_gflops": round(fp32, 1),
                              "gemm_bf16_gflops": None if bf16 is None else round(bf16, 1),
                              "update_share_of_gemm": None if own is None else round(gflops / own, 3)}
    step_s = bench_train_step(cpu_cfg, 10 * updates)
    result.update(train_step_s=round(step_s, 4), train_updates_per_s_alone=round(1 / step_s, 3))
    if slots > 1:
        side = bench_train_side_by_side(cpu_cfg, 10 * updates, slots)
        result["train_step_s_side_by_side"] = [round(v, 4) for v in side]
        step_s = float(np.median(side))
    result["train_updates_per_s_machine"] = round(slots / step_s, 3)  # all slots busy
    # what a cpu-profile run costs: the random phase at the env's speed, then one update per step
    run_s = cpu_cfg.learning_starts * env_step_ms / 1e3 + cpu_cfg.total_updates * step_s
    result["train_run_min_cpu_predicted"] = round(run_s / 60, 1)
    if paper is None:
        return result
    # without native bf16 a paper-size bf16 update runs torch's reference convolutions: minutes, not seconds
    result.update(update_s_paper_bf16=round(bench_update(dataclasses.replace(paper, precision="bf16"), updates), 3)
                  if cpu_bf16_native() else None, update_s_paper_fp32=round(bench_update(paper, updates), 3))
    return result


@app.command("bench")
def bench_cmd(
    as_json: bool = typer.Option(False, "--json", help="print one JSON object only"),
    steps: int = typer.Option(300, "--steps", min=10, help="env steps per measurement"),
    updates: int = typer.Option(2, "--timed-updates", min=0, help="timed updates per paper network, 5x as many for "
                                "the cpu one and 10x as many training steps of the cpu profile (0: skip)"),
    paper_size: bool = typer.Option(False, "--paper", help="also time the paper-size network's update (fp32, "
                                    "and bf16 where native): minutes on a 2-core machine"),
    sets: list[str] = SetOpt,
) -> None:
    """Benchmark the environment, the double-DQN update (its GFLOPS beside the machine's GEMM rate) and
    training steps, one run alone and as many side by side as reproduce would run (medians; each
    training on its config's train_threads); --paper adds the paper network's update; --set changes the env's world
    (e.g. --set shift=house)."""
    world = parse_sets(sets)
    sam, stcom = (bench_env(load_config(None, m, world), steps) for m in ("sam-vfm-sig", "st-com"))
    result: dict[str, Any] = {
        "env_sam_step_ms": round(sam["step_ms"], 3), "env_stcom_step_ms": round(stcom["step_ms"], 3),
        "env_reset_ms": round(sam["reset_ms"], 3), "scans_per_step": round(sam["scans_per_step"], 3),
        "scans_per_step_stcom": round(stcom["scans_per_step"], 3), "steps": sam["steps"],
        "cpu_count": os.cpu_count(), "cores": available_cores(), **cpu_facts(), "env_sets": list(sets)}
    paper, cpu_cfg = load_config(None, "sam-vfm-sig"), load_config(CONFIG_DIR / "cpu.toml", "sam-vfm-sig")
    slots = max(available_cores() // cpu_cfg.train_threads, 1)
    result.update(train_threads=cpu_cfg.train_threads, train_slots=slots, eval_threads=EVAL_THREADS)
    for key, c in (("replay_bytes_per_transition", paper), ("replay_bytes_per_transition_cpu", cpu_cfg)):
        result[key] = round(Replay(c.replay_size, c).nbytes / c.replay_size)
    if updates:
        result.update(bench_networks(cpu_cfg, paper if paper_size else None, updates, slots, sam["step_ms"]))
    if as_json:
        print(json.dumps(result))
        return
    table = Table(title="vfm.py bench (medians)")
    table.add_column("measure")
    table.add_column("value", justify="right")
    for k, v in result.items():
        table.add_row(k, str(v))
    out_console.print(table)


if __name__ == "__main__":
    sys.exit(main())
