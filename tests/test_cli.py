import json

import numpy as np

from magijax.cli import main
from magijax.metrics import CoverageTracker, surface_samples


def test_scenes_lists_bundled(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("vizdoom_my_way_home"))
    assert "indoor" in row and " 304 " in row


def test_help_lists_every_setting(capsys):
    """``--help`` prints every ExploreConfig flag (a help text with a bare % once made argparse raise)."""
    import pytest

    from magijax.config import field_names

    with pytest.raises(SystemExit) as exit_:
        main(["explore", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert all(f"--{name.replace('_', '-')}" in out for name in field_names())
    assert "1.5 % of S" in " ".join(out.split())


def test_capture_writes_outputs_consistent_with_metrics(tmp_path, castle):
    out = tmp_path / "cap"
    assert main(["capture", "--scene", "castle_60m", "--height", "24", "--width", "40", "--samples", "5000",
                 "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["views"] == 5 and len(m["coverage"]) == 5
    assert all(b >= a for a, b in zip(m["coverage"], m["coverage"][1:]))
    import trimesh

    cloud = np.asarray(trimesh.load(out / "reconstruction.ply").vertices)
    tracker = CoverageTracker(surface_samples(castle, 5000, seed=0), 0.0136 * castle.scale)
    assert tracker.update(cloud) == m["final_coverage"]
    assert (out / "rgb_00.png").is_file() and (out / "depth_04.png").is_file()


def test_errors_are_reported_not_raised(capsys, tmp_path):
    assert main(["capture", "--scene", str(tmp_path / "missing.ply"), "--out", str(tmp_path)]) == 2
    assert "missing.ply" in capsys.readouterr().err


def test_grid_refuses_bad_specs_with_one_line(capsys, tmp_path):
    bad = tmp_path / "grid.json"
    bad.write_text('{"scene": "castle_60m"}')
    assert main(["grid", "--specs", str(bad), "--out", str(tmp_path / "g")]) == 2
    assert "JSON list of episode specs" in capsys.readouterr().err
    bad.write_text('[{"scene": "castle_60m", "n_beamz": 3}]')
    assert main(["grid", "--specs", str(bad), "--out", str(tmp_path / "g"), "--preset", "tiny"]) == 2
    assert "n_beamz" in capsys.readouterr().err
