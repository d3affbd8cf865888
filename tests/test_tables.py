"""Tables 4.1-4.4 and Figure 4.1: the authors' released evaluation must give the paper's numbers."""
import csv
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
        assert f"| {method.upper()} | 200 | {g} | {gs} |" in md
    # the text's PE (mean over episodes > 1 m) is about 6% higher than the tables' (sum / 200)
    sig_text = float(rows[("sam-vfm-sig", "pe_text")]["mean"])
    assert 1.03 < sig_text / 6479.335 < 1.10
    assert "no runs for: frontier" in capsys.readouterr().err
    img = iio.imread(tmp_path / "figure-4-1.png")
    assert img.shape[1] > 1000 and img.std() > 5


def test_bootstrap_ci_is_seeded_and_brackets_the_mean():
    v = np.random.default_rng(3).normal(10, 2, 200)
    lo, hi = vfm.bootstrap_ci(v)
    assert lo < v.mean() < hi and (lo, hi) == vfm.bootstrap_ci(v)
    assert hi - lo == pytest.approx(2 * 1.96 * v.std() / np.sqrt(200), rel=0.15)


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


def _rows() -> dict:
    by_method, _ = vfm.load_runs([AUTHORS])
    return {m: vfm.method_table_row(recs) for m, recs in by_method.items()}


def test_the_authors_evaluation_shows_all_four_claims_and_tables_md_says_so(tmp_path):
    claims = vfm.paper_claims(_rows())
    assert [ok for _, ok, _ in claims] == [True, True, True, True]
    assert "GRER SAM-VFM-SIG 0.502 vs SAM-VFM 0.839" in claims[0][2] and claims[3][2] == "0 of 200"
    assert vfm.main(["tables", "--runs", str(AUTHORS), "--out", str(tmp_path)]) == 0
    md = (tmp_path / "tables.md").read_text()
    assert md.count("**holds**") == 4 and "does NOT hold" not in md


def test_a_claim_that_fails_is_reported_with_its_numbers():
    rows = _rows()
    rows["sam"]["grer"]["mean"] = 0.7  # now SAM-VFM (0.839) is no better than SAM
    rows["st-com"]["ce"]["mean"] = 800.0  # below RAND's 834.3
    rows["sam-vfm-sig"]["failures"] = 2
    c1, c2, c3, c4 = vfm.paper_claims(rows)
    assert c1[1] is True and "GRER SAM-VFM-SIG 0.502 vs SAM 0.700" in c1[2]
    assert c2[1] is False and "SAM 0.700" in c2[2]
    assert c3[1] is False and "not beaten on both by ST-COM" in c3[2]
    assert c4 == ("SAM-VFM-SIG fails 0 of its episodes", False, "2 of 200")
    del rows["st-com"]
    c1, c2, c3, c4 = vfm.paper_claims(rows)
    assert c1[1] is None and c1[2] == "not checked: no runs for ST-COM" and c3[1] is None
    assert c2[1] is False and c4[1] is False  # these need no ST-COM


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
    row = next(l for l in md.splitlines() if l.startswith("| SIG-NO-PENALTY | 2 |"))
    assert row.endswith("| - | - |")  # no paper value beside an ablation
    assert any(l.startswith("| SAM-VFM-SIG | 200 |") and l.endswith("| 0.502 | 0.452 |") for l in md.splitlines())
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
                        (["method=sam"], "--method"), (["net_width=wide"], "expected int")]:
        with pytest.raises(vfm.KitError, match=needle):
            vfm.parse_sets(bad)
    with pytest.raises(vfm.KitError, match="names another method"):
        vfm.load_config(None, "sam-vfm-sig", vfm.parse_sets(["label=sam"]))
    with pytest.raises(vfm.KitError, match="label"):
        vfm.load_config(None, "sam-vfm-sig", vfm.parse_sets(["label=Has Spaces"]))
    assert vfm.load_config(None, "sam").label == "sam"  # the default label is the method's name
