"""Tables 4.1-4.4 and Figure 4.1: the authors' released evaluation must give the paper's numbers."""
import csv
import math
import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

import vfm

AUTHORS = Path(__file__).parent / "data" / "authors-eval-seed9.jsonl"

# The paper's Tables 4.1-4.4 at their printed precision (the paper, Section 4): GRER mean (std), CE mean,
# PE as the tables computed it (sum over episodes > 1 m / 200), failures of 200.
PAPER = {
    "sam-vfm-sig": ("0.502", "0.452", "2906.4", "6479.3", 0),
    "sam-vfm": ("0.839", "0.470", "1847.8", "5402.7", 0),
    "sam": ("1.659", "1.738", "1882.8", "4326.8", 2),
    "st-com": ("1.151", "1.421", "1437.2", "5480.6", 4),
    "rand": ("3.420", "2.603", "834.3", "3083.4", 7),
}


def test_authors_file_gives_the_papers_tables(tmp_path, capsys):
    assert vfm.main(["tables", "--runs", str(AUTHORS), "--out", str(tmp_path)]) == 0
    md = (tmp_path / "tables.md").read_text()
    rows = {(r["method"], r["metric"]): r for r in csv.DictReader(open(tmp_path / "tables.csv"))}
    for method, (g, gs, ce, pe, fails) in PAPER.items():
        assert f"{float(rows[(method, 'grer')]['mean']):.3f}" == g
        assert f"{float(rows[(method, 'grer')]['std']):.3f}" == gs
        assert f"{float(rows[(method, 'ce')]['mean']):.1f}" == ce
        assert f"{float(rows[(method, 'pe_tables')]['mean']):.1f}" == pe
        assert int(rows[(method, "failures")]["mean"]) == fails
        assert f"| {method.upper()} | 1 | 200 | {g} | {gs} |" in md
    # the text's PE (mean over episodes > 1 m) is about 6% higher than the tables' (sum / 200)
    sig_text = float(rows[("sam-vfm-sig", "pe_text")]["mean"])
    assert 1.03 < sig_text / 6479.335 < 1.10
    assert "no runs for: frontier" in capsys.readouterr().err
    img = iio.imread(tmp_path / "figure-4-1.png")
    assert img.shape[1] > 1000 and img.std() > 5


def _records(method: str, grer: np.ndarray, train_seeds=(None,)) -> list[dict]:
    """Episode records of a method: grer[k, room] for its k-th training run."""
    grer = np.atleast_2d(grer)
    return [{"method": method, "seed": 9, "train_seed": k, "episode": e, "found": True, "failed": False,
             "commands": 10, "explored_px": 1000, "distance_m": 2.0, "grer": float(g), "ce": 100.0, "pe": 500.0,
             "stuck_streak": 0} for k, row in zip(train_seeds, grer) for e, g in enumerate(row)]


def test_bootstrap_is_seeded_and_its_interval_covers_rooms_and_training_runs():
    rng = np.random.default_rng(3)
    one = rng.normal(10, 2, (1, 200))
    lo, hi = vfm._interval(vfm.bootstrap([one], vfm._nanmean_rows)[:, 0])
    assert lo < one.mean() < hi and (lo, hi) == vfm._interval(vfm.bootstrap([one], vfm._nanmean_rows)[:, 0])
    assert hi - lo == pytest.approx(2 * 1.96 * one.std() / np.sqrt(200), rel=0.15)  # rooms only: the classic CI
    # Three training runs that disagree (means 9, 10, 11): the interval must widen to cover that luck
    # too, beyond what the same 600 values would give if they were 600 rooms of one run.
    runs = one + np.array([[-1.0], [0.0], [1.0]])
    row = vfm.metric_summary(runs)
    pooled = vfm.metric_summary(runs.reshape(1, -1))
    assert row["runs"] == 3 and row["mean"] == pytest.approx(pooled["mean"])
    assert (row["high"] - row["low"]) > 2 * (pooled["high"] - pooled["low"])


def test_iqm_is_the_mean_of_the_middle_half():
    assert vfm.iqm(np.arange(100.0)) == pytest.approx(49.5)
    assert vfm.iqm(np.array([1.0, 2, 3, 4, 5, 6, 7, 1e9])) == pytest.approx(4.5)  # an outlier does not move it


def test_a_method_whose_runs_played_other_rooms_is_refused():
    recs = _records("sam", np.ones((2, 3)), (1000, 1001))[:-1]  # the second run lacks room 2
    with pytest.raises(vfm.KitError, match="training seed 1001 has other rooms"):
        vfm.score_matrix(recs, "grer")


def test_a_run_that_plays_a_room_twice_is_refused_not_kept_once():
    recs = _records("sam", np.ones((1, 3)), (1000,))
    twice = recs + [{**recs[1], "seed": 1}]  # room 1 of another seed: the same number, another room
    with pytest.raises(vfm.KitError, match="sam: training seed 1000 plays room 1 twice"):
        vfm.score_matrix(twice, "grer")


def test_claims_pair_no_rooms_of_two_seeds():
    sam = _records("sam", np.ones((1, 3)), (1000,))
    rand = [{**r, "seed": 1} for r in _records("rand", np.ones((1, 3)), (None,))]
    with pytest.raises(vfm.KitError, match="sam and rand: records of room seeds 1, 9; a paired comparison is on one"):
        vfm.compare(sam, rand, "grer")


def test_paired_comparison_verdicts():
    rng = np.random.default_rng(0)
    rooms = rng.gamma(2.0, 0.5, 200)  # some rooms are hard for everyone: pairing removes that spread
    good = _records("a", rooms[None] * np.array([[0.6], [0.7], [0.65]]), (1, 2, 3))
    bad = _records("b", rooms[None] * np.array([[1.0], [1.1], [0.9]]), (1, 2, 3))
    c = vfm.compare(good, bad, "grer")  # lower GRER is better
    assert c["verdict"] == "holds" and c["high"] < 0 and c["p_better"] > 0.9
    assert vfm.compare(bad, good, "grer")["verdict"] == "does not hold"
    noisy = _records("c", rooms[None] * rng.uniform(0.5, 1.5, (3, 200)), (1, 2, 3))
    same = vfm.compare(noisy, _records("d", rooms[None] * rng.uniform(0.5, 1.5, (3, 200)), (1, 2, 3)), "grer")
    assert same["verdict"] == "inconclusive" and same["low"] < 0 < same["high"] and 0.4 < same["p_better"] < 0.6
    assert vfm.combine(["holds", "holds"]) == "holds" and vfm.combine(["holds", "inconclusive"]) == "inconclusive"
    assert vfm.combine(["holds", "does not hold", "inconclusive"]) == "does not hold"


def _jsonl(path: Path, records: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def test_compare_pairs_an_ablation_with_its_base_gathered_from_a_file_per_training_seed(tmp_path, capsys):
    rooms = np.random.default_rng(1).gamma(2.0, 0.5, 100)
    base = _records("sam", rooms[None] * np.array([[1.0], [1.2]]), (1000, 1001))
    abl = [_jsonl(tmp_path / f"p{k}.jsonl", _records("sam-p", rooms[None] * f, (k,))) for k, f in ((1000, 0.6), (1001, 0.7))]
    argv = ["compare", "--b", str(_jsonl(tmp_path / "sam.jsonl", base)), "--key", "grer", "--key", "ce"]
    assert vfm.main(argv + [arg for p in abl for arg in ("--a", str(p))]) == 0
    out = capsys.readouterr().out
    grer, ce = out.splitlines()[:2]
    assert grer.startswith("GRER: SAM-P - SAM = -0.") and grer.endswith("P(SAM-P better) = 1.00: holds")  # every room
    assert ce.startswith("CE: SAM-P - SAM = +0.0") and ": inconclusive (" in ce  # the same CE everywhere
    assert "| SAM-P | 1001 | 100 |" in out and "| SAM | 1000 | 100 |" in out  # every run on its own
    assert "| method | train seed |" in out and "## Appendix" not in out
    # the same training seed twice, two methods on one side, one method on both: one line, exit 2
    for a in ([abl[0], abl[0]], [abl[0], tmp_path / "sam.jsonl"], [tmp_path / "sam.jsonl"]):
        assert vfm.main(["compare", "--b", str(tmp_path / "sam.jsonl")] + [x for p in a for x in ("--a", str(p))]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "plays room 0 twice" in err[0] and "records of 2 methods (sam, sam-p)" in err[1] and "both hold sam" in err[2]
    assert vfm.main(argv + ["--a", str(abl[0]), "--key", "speed"]) == 2
    assert "unknown metric 'speed'" in capsys.readouterr().err
    seed1 = _jsonl(tmp_path / "s1.jsonl", [{**r, "seed": 1} for r in _records("sam-p", rooms[None] * 0.6, (1000,))])
    assert vfm.main(argv + ["--a", str(seed1)]) == 2  # the gate's rooms against seed 9's are not a pairing
    assert "sam-p and sam: records of room seeds 1, 9" in capsys.readouterr().err
    assert vfm.main(argv + ["--a", str(seed1), "--a", str(abl[1])]) == 2  # one side on two seeds
    assert "sam-p and sam: records of room seeds 1, 9" in capsys.readouterr().err
    # a PE no episode of B defines (every episode <= 1 m): a NaN difference, inconclusive, no crash
    short = _jsonl(tmp_path / "short.jsonl", [{**r, "distance_m": 0.5, "pe": None} for r in base])
    assert vfm.main(["compare", "--a", str(abl[0]), "--a", str(abl[1]), "--b", str(short), "--key", "pe_text"]) == 0
    assert "PE: SAM-P - SAM is undefined (a side with no defined value): inconclusive" in capsys.readouterr().out


def test_ce_and_pe_are_derived_when_absent():
    rec = vfm.complete_record({"method": "x", "episode": 0, "found": True, "failed": False, "commands": 4,
                               "explored_px": 1000, "distance_m": 0.8, "grer": 0.1})
    assert rec["ce"] == 250 and rec["pe"] is None
    rec = vfm.complete_record({**rec, "distance_m": 2.0, "pe": 12.0})
    assert rec["pe"] == 12.0  # a present value is kept


def test_malformed_line_names_file_and_line(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    lines = AUTHORS.read_text().splitlines()[:3]
    rec = json.loads(lines[1])
    rec["commands"] = "many"
    bad.write_text("\n".join([lines[0], json.dumps(rec), lines[2]]) + "\n")
    assert vfm.main(["tables", "--runs", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert f"{bad}:2: 'commands'" in capsys.readouterr().err
    assert not (tmp_path / "o" / "tables.md").exists()


def test_a_method_in_two_inputs_is_refused(tmp_path, capsys):
    assert vfm.main(["tables", "--runs", str(AUTHORS), "--runs", str(AUTHORS), "--out", str(tmp_path)]) == 2
    assert "is in both" in capsys.readouterr().err


def test_the_authors_evaluation_shows_all_four_claims_and_tables_md_says_so(tmp_path):
    by_method, _ = vfm.load_runs([AUTHORS])
    claims = vfm.paper_claims(by_method)
    assert [verdict for _, verdict, _, _ in claims] == ["holds"] * 4
    assert any(l.startswith("GRER: SAM-VFM-SIG - SAM-VFM = -0.337 [") for l in claims[0][2])
    assert claims[3][2] == ["0 of 200 episodes failed"]
    assert vfm.main(["tables", "--runs", str(AUTHORS), "--out", str(tmp_path)]) == 0
    md = (tmp_path / "tables.md").read_text()
    assert md.count(": **holds**") == 4 and "**does not hold**" not in md and "**inconclusive**" not in md
    assert "| SAM-VFM-SIG | - | 200 | 0.502 |" in md  # the appendix: one run, no training seed recorded


def test_the_claims_name_their_methods_whatever_the_kits_list_of_methods(monkeypatch):
    """A method added to the kit, or its list reordered, changes no claim: each names the paper's methods."""
    by_method, _ = vfm.load_runs([AUTHORS])
    claims = vfm.paper_claims(by_method)
    monkeypatch.setattr(vfm, "LEARNED_METHODS", ("st-com", "sam", "sam-vfm", "sam-vfm-sig"))
    assert vfm.paper_claims(by_method) == claims
    assert [l.split(" = ")[0] for l in claims[0][2][:3]] == [
        "GRER: SAM-VFM-SIG - SAM-VFM", "GRER: SAM-VFM-SIG - SAM", "GRER: SAM-VFM-SIG - ST-COM"]


def test_a_claim_that_fails_is_reported_with_its_numbers():
    by_method, _ = vfm.load_runs([AUTHORS])
    for r in by_method["sam"]:
        r["grer"] = 0.2 * r["grer"]  # SAM (now 0.332) explores better than SAM-VFM (0.839) and SIG (0.502)
    for r in by_method["sam-vfm-sig"][:2]:
        r["failed"] = True
    c1, c2, c3, c4 = vfm.paper_claims(by_method)
    assert c2[1] == "does not hold" and any(l.startswith("GRER: SAM-VFM - SAM = +") and l.endswith("does not hold")
                                            for l in c2[2])
    assert c4 == ("SAM-VFM-SIG fails 0 of its episodes", "does not hold", ["2 of 200 episodes failed"], False)
    del by_method["st-com"]
    c1, c2, c3, c4 = vfm.paper_claims(by_method)
    assert c1[1] is None and c1[2] == ["not checked: no runs for ST-COM"] and c3[1] is None
    assert c2[1] == "does not hold" and c4[1] == "does not hold"  # these need no ST-COM


def test_a_verdict_on_one_training_run_is_marked_an_anecdote_in_its_line_and_its_claim():
    """One training run of a trained method spans rooms only: every verdict resting on it says so; RAND, never
    trained, marks nothing; the authors' file (no training seed recorded) marks nothing."""
    rooms, share = np.random.default_rng(0).gamma(2.0, 0.5, 200), {"sam-vfm-sig": 0.5, "sam-vfm": 0.7, "sam": 1.0,
                                                                    "st-com": 1.2, "rand": 3.0}
    runs = {"rand": (np.ones((1, 1)), (None,)), "one": (np.ones((1, 1)), (1000,)),
            "three": (np.array([[0.9], [1.0], [1.1]]), (1, 2, 3))}

    def method(m: str, n: str) -> list[dict]:  # the better a method's GRER, the better its CE and PE
        recs = _records(m, rooms[None] * share[m] * runs[n][0], runs[n][1])
        return [{**r, "ce": 100 / r["grer"], "pe": 500 / r["grer"]} for r in recs]

    for n, marked in (("one", True), ("three", False)):
        by_method = {m: method(m, "rand" if m == "rand" else n) for m in share}
        claims = vfm.paper_claims(by_method)
        assert [c[3] for c in claims] == [marked] * 4
        assert all(line.endswith("(1 run: rooms only)") == marked for c in claims[:3] for line in c[2])
        md = vfm.tables_markdown({}, by_method, {})
        assert md.count(": **holds** (1 run: rooms only)") == 4 * marked and md.count(": **holds**") == 4
        assert ("\n(1 run: rooms only): the verdict rests on one training run" in md) == marked
        vs_rand = vfm.compare(by_method["st-com"], by_method["rand"], "grer")  # power counts the trained side's runs
        assert vs_rand["runs"] == vs_rand["trained_runs"] == (1 if marked else 3)
    both_untrained = vfm.compare(method("rand", "rand"), [{**r, "method": "frontier"} for r in method("rand", "rand")],
                                 "grer")
    assert both_untrained["trained_runs"] is None and both_untrained["runs"] == 1 and not vfm.rooms_only(both_untrained)
    assert not any(c[3] for c in vfm.paper_claims(vfm.load_runs([AUTHORS])[0]))


def test_tables_of_several_training_runs_show_each_run_and_the_aggregate(tmp_path):
    rng = np.random.default_rng(1)
    runs = tmp_path / "sam.jsonl"
    recs = _records("sam", rng.gamma(2.0, 0.5, (3, 20)), (1000, 1001, 1002))
    runs.write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert vfm.main(["tables", "--runs", str(runs), "--out", str(tmp_path / "t")]) == 0
    md = (tmp_path / "t" / "tables.md").read_text()
    assert "| SAM | 3 | 60 |" in md  # Table 4.1: three runs, 60 episodes
    for k in (1000, 1001, 1002):  # the appendix: each run on its own
        mine = np.mean([r["grer"] for r in recs if r["train_seed"] == k])
        assert f"| SAM | {k} | 20 | {mine:.3f} |" in md
    rows = {(r["method"], r["metric"]): r for r in csv.DictReader(open(tmp_path / "t" / "tables.csv"))}
    assert rows[("sam", "grer")]["runs"] == "3" and float(rows[("sam", "grer")]["iqm"]) > 0


def test_stuck_and_barren_runs_are_columns_of_table_4_4_and_the_appendix_and_rows_of_the_csv(tmp_path):
    """Each run metric: its longest run and the episodes with one of run_of or more; '-' where unrecorded."""
    long, loop = vfm.BARREN_RUN_COMMANDS, vfm.GATE_MAX_STREAK
    recs = [{**r, "barren_streak": b, "stuck_streak": s} for r, b, s in zip(
        _records("sam", np.ones((2, 3)), (1000, 1001)), (2, long, 7, 1, long + 5, 0), (1, loop + 2, 3, 0, 2, loop))]
    rand = _records("rand", np.ones(3))  # stuck runs of 0, recorded before barren runs existed
    path = tmp_path / "runs.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in recs + rand))
    assert vfm.main(["tables", "--runs", str(path), "--out", str(tmp_path / "t")]) == 0
    md = (tmp_path / "t" / "tables.md").read_text()
    assert f"| SAM | 0 / 6 | 2 / 200 | {loop + 2} | 2 / 6 | {long + 5} | 2 / 6 |" in md
    assert "| RAND | 0 / 3 | 7 / 200 | 0 | 0 / 3 | - | - |" in md
    assert "| SAM | 1000 | 3 | 1.000 |" in md and md.count(f" | {loop + 2} | 1 / 3 | {long} | 1 / 3 |") == 1  # t1000
    rows = {(r["method"], r["metric"]): r for r in csv.DictReader(open(tmp_path / "t" / "tables.csv"))}
    assert rows[("sam", "barren_longest")]["mean"] == str(long + 5) and rows[("sam", "barren_longest")]["n"] == "6"
    assert rows[("sam", f"barren_{long}_or_more")]["mean"] == "2" and rows[("rand", "barren_longest")]["mean"] == ""
    assert rows[("sam", "stuck_longest")]["mean"] == str(loop + 2) and rows[("sam", f"stuck_{loop}_or_more")]["mean"] == "2"


def _untrained_model(path: Path, cfg: "vfm.Config") -> Path:
    """A weights-only model file of an untrained network (enough to play a few commands)."""
    import torch
    torch.manual_seed(0)
    torch.save({"meta": vfm.net_meta(cfg), "model": vfm.build_qnet(cfg).state_dict()}, path)
    return path


def test_an_ablation_is_a_set_option_with_its_own_label_beside_the_real_method(tmp_path, capsys):
    smoke = Path(__file__).resolve().parents[1] / "configs" / "smoke.toml"
    model = _untrained_model(tmp_path / "m.pt", vfm.load_config(smoke, "sam-vfm-sig"))
    run = tmp_path / "ablation"
    base = ["eval", "-m", "sam-vfm-sig", "-c", str(smoke), "--checkpoint", str(model), "-n", "2",
            "--budget", "5", "--set", "penalty=none"]
    assert vfm.main(base + ["--set", "label=sig-no-penalty", "-o", str(run)]) == 0
    cfg = (run / "config.toml").read_text()
    assert 'penalty = "none"' in cfg and 'label = "sig-no-penalty"' in cfg and 'method = "sam-vfm-sig"' in cfg
    assert {json.loads(l)["method"] for l in (run / "episodes.jsonl").read_text().splitlines()} == {"sig-no-penalty"}
    assert vfm.main(["tables", "--runs", str(AUTHORS), "--runs", str(run), "--out", str(tmp_path / "t")]) == 0
    md = (tmp_path / "t" / "tables.md").read_text()
    row = next(l for l in md.splitlines() if l.startswith("| SIG-NO-PENALTY | 1 | 2 |"))
    assert row.endswith("| - | - |")  # no paper value beside an ablation
    assert any(l.startswith("| SAM-VFM-SIG | 1 | 200 |") and l.endswith("| 0.502 | 0.452 |") for l in md.splitlines())
    # without a label of its own the ablation would pose as the method, and sit beside it refused
    same = tmp_path / "unlabelled"
    assert vfm.main(base + ["-o", str(same)]) == 0
    assert vfm.main(["tables", "--runs", str(AUTHORS), "--runs", str(same), "--out", str(tmp_path / "u")]) == 2
    assert "is in both" in capsys.readouterr().err


def test_set_options_are_read_as_toml_values_and_checked_like_a_config():
    got = vfm.parse_sets(["lr=0.001", "use_vfm=false", "penalty=none", 'label="x-1"', "net_width = 16"])
    assert got == {"lr": 0.001, "use_vfm": False, "penalty": "none", "label": "x-1", "net_width": 16}
    assert vfm.parse_sets(["lr=1"]) == {"lr": 1.0}  # an int for a float field, as in a TOML file
    for bad, needle in [(["lr"], "KEY=VALUE"), (["nope=1"], "unknown field 'nope'"),
                        (["method=sam"], "--method"), (["net_width=wide"], "expected int"),
                        (["train_threads=1.5"], "expected int")]:
        with pytest.raises(vfm.KitError, match=needle):
            vfm.parse_sets(bad)
    with pytest.raises(vfm.KitError, match="names another method"):
        vfm.load_config(None, "sam-vfm-sig", vfm.parse_sets(["label=sam"]))
    with pytest.raises(vfm.KitError, match="'train_threads' = 0: must be >= 1"):
        vfm.load_config(None, "sam", vfm.parse_sets(["train_threads=0"]))
    with pytest.raises(vfm.KitError, match="label"):
        vfm.load_config(None, "sam-vfm-sig", vfm.parse_sets(["label=Has Spaces"]))
    assert vfm.load_config(None, "sam").label == "sam"  # the default label is the method's name


def test_models_of_several_training_seeds_share_one_run_directory_in_order_and_resume(tmp_path, monkeypatch):
    smoke = Path(__file__).resolve().parents[1] / "configs" / "smoke.toml"
    models = []
    for k in (1000, 1001):  # two models, each saying which training run made it
        cfg = vfm.load_config(smoke, "sam", {"train_seed": k})
        models.append(_untrained_model(tmp_path / f"sam-t{k}.pt", cfg))
    shelf = vfm.Artifacts(tmp_path.parent, models=tmp_path)
    assert shelf.shipped("sam") == models and shelf.shipped("sam-vfm") == []
    base = ["eval", "-m", "sam", "-c", str(smoke), "-n", "2", "--budget", "4",
            "--checkpoint", str(models[0]), "--checkpoint", str(models[1])]
    assert vfm.main(base + ["-o", str(tmp_path / "clean")]) == 0
    lines = [json.loads(l) for l in (tmp_path / "clean" / "episodes.jsonl").read_text().splitlines()]
    assert [(r["train_seed"], r["episode"]) for r in lines] == [(1000, 0), (1000, 1), (1001, 0), (1001, 1)]
    summary = json.loads((tmp_path / "clean" / "summary.json").read_text())
    assert summary["train_seeds"] == [1000, 1001] and summary["episodes"] == 4
    source = json.loads((tmp_path / "clean" / "source.json").read_text())
    assert [m["train_seed"] for m in source["models"]] == [1000, 1001]
    # Interrupted in the second model's rooms, a rerun finishes to the clean run's bytes.
    real, calls = vfm.run_episode, []

    def flaky(env, policy, seed, episode):
        calls.append((env.cfg.train_seed, episode))
        if calls[-1] == (1001, 1) and calls.count((1001, 1)) == 1:
            raise KeyboardInterrupt
        return real(env, policy, seed, episode)

    monkeypatch.setattr(vfm, "run_episode", flaky)
    assert vfm.main(base + ["-o", str(tmp_path / "cut")]) == 130
    assert len((tmp_path / "cut" / "episodes.jsonl").read_text().splitlines()) == 3
    assert vfm.main(base + ["-o", str(tmp_path / "cut")]) == 0
    assert (tmp_path / "cut" / "episodes.jsonl").read_bytes() == (tmp_path / "clean" / "episodes.jsonl").read_bytes()
    # The same model twice, or other models into the folder, are refused with one line.
    assert vfm.main(["eval", "-m", "sam", "-c", str(smoke), "-n", "2", "--checkpoint", str(models[0]),
                     "--checkpoint", str(models[0]), "-o", str(tmp_path / "twice")]) == 2
    assert vfm.main(["eval", "-m", "sam", "-c", str(smoke), "-n", "2", "--budget", "4",
                     "--checkpoint", str(models[1]), "-o", str(tmp_path / "clean")]) == 2


def test_an_inconclusive_verdict_says_what_the_runs_could_detect():
    """Two methods whose run means spread widely (training luck): the interval's half-width gives the
    smallest difference 80% power would find, and the runs per method that would make a difference
    this size conclusive; a smaller observed difference needs more runs."""
    rng = np.random.default_rng(1)
    rooms = rng.gamma(2.0, 0.5, 200)
    a = _records("sam-vfm", rooms[None] * np.array([[0.8], [1.2], [1.0]]), (1, 2, 3))
    b = _records("sam", rooms[None] * np.array([[0.7], [1.3], [1.1]]), (1, 2, 3))
    c = vfm.compare(a, b, "grer")
    half = (c["high"] - c["low"]) / 2
    assert c["verdict"] == "inconclusive" and c["runs"] == 3
    assert c["detectable"] == pytest.approx(half * (1.959964 + 0.841621) / 1.959964)
    assert c["runs_needed"] == math.ceil(3 * (half / abs(c["diff"])) ** 2) > 3
    smaller = vfm.power(c["diff"] / 2, c["low"], c["high"], 3)
    assert smaller["runs_needed"] >= 3 * c["runs_needed"]
    line = vfm._comparison_line("sam-vfm", "sam", c)
    assert f"~{c['runs_needed']} runs per method" in line and "80% power" in line
    assert "power" not in vfm._comparison_line("sam-vfm", "sam", {**c, "verdict": "holds"})


def test_every_committed_summary_and_gate_verdict_is_what_the_code_makes_of_its_folders_records():
    """The shipped evidence holds one summary shape: each summary.json is summarize() of its episodes.jsonl,
    and each gate verdict's stuck and barren runs are run_summary() of its model's records."""
    root = Path(__file__).resolve().parents[1] / "artifacts"
    summaries, gates = sorted(root.rglob("summary.json")), sorted(root.rglob("gate.json"))
    assert len(summaries) >= 60 and len(gates) >= 30
    for path in summaries:
        assert json.loads(path.read_text()) == vfm.summarize(vfm.parse_records(path.parent / "episodes.jsonl")), path
    for path in gates:
        runs = vfm.by_training_run(vfm.parse_records(path.parent / "episodes.jsonl"))
        for v in json.loads(path.read_text()):
            recs = runs[v["train_seed"]]
            assert (v["stuck"], v["barren"]) == (vfm.run_summary(recs, "stuck"), vfm.run_summary(recs, "barren")), path
            assert v["rooms"] == len(recs) and v["failures"] == vfm.count_failures(recs), path
