"""gdm-map: the GP map of a flight log, against scikit-learn and the plume truth."""

import json
import subprocess
import sys

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from gdm_edge.env import episode_rng
from gdm_edge.flightlog import load
from gdm_edge.gp import GPConfig
from gdm_edge.grid import Grid
from gdm_edge.plume import sample_plume


def cli(module, *args):
    return subprocess.run([sys.executable, "-c", f"from {module} import cli; cli()", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def dry_flight(tmp_path_factory, tiny_onnx):
    d = tmp_path_factory.mktemp("map")
    p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(tiny_onnx), "--gas", "very_unstable", "--seed", "3",
            "--log", str(d / "f.jsonl"), "--json")
    assert p.returncode == 0, p.stderr
    grid = Grid(16)
    field = sample_plume(episode_rng(3), "very_unstable", grid).field(grid)
    (d / "truth.json").write_text(json.dumps({"field": field.tolist(), "obstacle_cells": []}))
    return d, field


def test_map_equals_sklearn_and_scores_against_truth(dry_flight):
    d, field = dry_flight
    png = d / "figs" / "map.png"  # a folder that does not exist yet
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(d / "truth.json"), "-o", str(png), "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert png.stat().st_size > 1000
    _, steps, _ = load(d / "f.jsonl")
    cells = []
    for s in steps:
        if tuple(s["cell"]) not in cells:
            cells.append(tuple(s["cell"]))
    X = np.array(cells, float)
    y = np.array([field[c] for c in cells])

    def sk(ell):
        return GaussianProcessRegressor(ConstantKernel(1.0, "fixed") * RBF(ell, "fixed"), alpha=1e-4,
                                        optimizer=None).fit(X, y)

    # the length scale gdm-map maps with is the candidate of highest marginal likelihood by the oracle
    lml = {c: sk(c).log_marginal_likelihood_value_ for c in GPConfig().candidates}
    assert out["length_scale"] == max(lml, key=lml.get)
    gp = sk(out["length_scale"])
    mean, std = gp.predict(Grid(16).coords(), return_std=True)
    assert out["mse"] == pytest.approx(np.mean((mean - field.ravel()) ** 2), rel=1e-6)
    assert out["uncertainty"] == pytest.approx(np.mean(std**2), rel=1e-6)
    assert out["unique_cells"] == len(cells)


def test_map_reads_a_truncated_log(dry_flight, tmp_path):
    d, _ = dry_flight
    text = (d / "f.jsonl").read_text()
    (tmp_path / "cut.jsonl").write_text(text[: len(text) - 40])  # footer cut mid-line
    p = cli("gdm_edge.map_cli", str(tmp_path / "cut.jsonl"), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["outcome"] == "truncated"
    p = cli("gdm_edge.map_cli", str(tmp_path / "missing.jsonl"), "--json")
    assert p.returncode == 2 and "not found" in p.stderr


def test_an_obstacle_flight_s_uncertainty_is_over_the_free_cells(tiny_onnx, tmp_path):
    """As training and gdm-eval average (DESIGN.md "Metrics over free cells"); before, gdm-map took
    all 256 cells' variance for an obstacle flight. And `steps` counts the moves, as the footer does."""
    from gdm_edge.grid import Obstacle

    log = tmp_path / "f.jsonl"
    p = cli("gdm_edge.fly_cli", "--dry-run", "--obstacle", "--model", str(tiny_onnx), "--seed", "3", "--log", str(log))
    assert p.returncode == 0, p.stderr
    header, steps, footer = load(log)
    out = json.loads(cli("gdm_edge.map_cli", str(log), "--json").stdout)
    free = np.ones((16, 16), bool)
    for r, c in Obstacle().cells():
        free[r, c] = False
    cells = list(dict.fromkeys(tuple(s["cell"]) for s in steps))
    X, y = np.array(cells, float), np.array([next(s["concentration"] for s in steps if tuple(s["cell"]) == c) for c in cells])
    gp = GaussianProcessRegressor(ConstantKernel(1.0, "fixed") * RBF(out["length_scale"], "fixed"), alpha=1e-4,
                                  optimizer=None).fit(X, y)
    _, std = gp.predict(Grid(16).coords(), return_std=True)
    assert out["uncertainty"] == pytest.approx(np.mean((std**2).reshape(16, 16)[free]), rel=1e-6)
    assert out["uncertainty"] != pytest.approx(np.mean(std**2), rel=1e-4)
    assert out["steps"] == footer["steps"] == 77


@pytest.mark.parametrize("record, needle", [
    ({"kind": "step", "step": 0}, "cell None"),
    ({"kind": "step", "step": 1, "cell": [16, 3], "concentration": 1.0}, "cell [16, 3]"),
    ({"kind": "step", "step": 1, "cell": [2, 3], "concentration": "x"}, "concentration 'x'"),
    ({"kind": "step", "step": "abc", "cell": [2, 3], "concentration": 1.0}, "step 'abc'"),  # was int('abc')
    ({"kind": "step", "step": None, "cell": [2, 3], "concentration": 1.0}, "step None"),
    # a sensor's garbage: its square made the MSE inf, printed "mse": Infinity (no JSON), exit 0
    ({"kind": "step", "step": 1, "cell": [2, 3], "concentration": 1e200}, "concentration 1e+200"),
    ({"kind": "step", "step": 1, "cell": [2, 3], "concentration": 10 ** 400}, "concentration 1000"),  # OverflowError
])
def test_a_malformed_step_record_is_one_line_exit_2(dry_flight, tmp_path, record, needle):
    d, _ = dry_flight
    header = (d / "f.jsonl").read_text().splitlines()[0]
    (tmp_path / "bad.jsonl").write_text(header + "\n" + json.dumps(record) + "\n")
    p = cli("gdm_edge.map_cli", str(tmp_path / "bad.jsonl"), "--json")
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and needle in lines[0] and "bad.jsonl" in lines[0], p.stderr


def test_a_log_line_json_cannot_hold_as_a_number_is_one_line_exit_2(dry_flight, tmp_path):
    """An integer of more than 4300 digits is a ValueError that is no JSONDecodeError: it was a
    traceback, exit 1 (as the last line, a cut-short write, it is skipped like any other)."""
    d, _ = dry_flight
    header, *rest = (d / "f.jsonl").read_text().splitlines()
    big = '{"kind": "step", "step": 1, "cell": [0, 1], "concentration": ' + "9" * 5000 + "}"
    (tmp_path / "bad.jsonl").write_text("\n".join([header, big, *rest]) + "\n")
    p = cli("gdm_edge.map_cli", str(tmp_path / "bad.jsonl"), "--json")
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "line 2 is not JSON" in lines[0], p.stderr
    (tmp_path / "cut.jsonl").write_text("\n".join([header, *rest, big]) + "\n")
    assert cli("gdm_edge.map_cli", str(tmp_path / "cut.jsonl"), "--json").returncode == 0


def test_a_log_with_no_gas_sample_is_refused_not_mapped_as_the_prior(dry_flight, tmp_path):
    """Every reading null (a sensor that never answered): gdm-map printed the prior's MSE and its
    length scale 1.0 as if fitted, exit 0."""
    d, _ = dry_flight
    header, *rest = (d / "f.jsonl").read_text().splitlines()
    recs = [json.loads(ln) for ln in rest]
    for r in recs:
        if r["kind"] == "step":
            r["concentration"] = None
    (tmp_path / "none.jsonl").write_text("\n".join([header, *map(json.dumps, recs)]) + "\n")
    p = cli("gdm_edge.map_cli", str(tmp_path / "none.jsonl"), "--truth", str(d / "truth.json"), "--json")
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "holds no gas sample (78 step records" in lines[0], p.stderr
    assert lines[0].endswith("nothing to map; its footer: completed"), lines[0]  # it pointed to the footer
    footless = [r for r in recs if r["kind"] != "footer"]  # gdm-fly killed: said "its footer names why"
    (tmp_path / "cut.jsonl").write_text("\n".join([header, *map(json.dumps, footless)]) + "\n")
    p = cli("gdm_edge.map_cli", str(tmp_path / "cut.jsonl"), "--json")
    assert p.returncode == 2 and p.stderr.strip().endswith(
        "nothing to map; no footer: gdm-fly ended before it wrote one (killed, or still flying)"), p.stderr


def test_a_png_that_cannot_be_written_is_one_line_exit_2_before_the_map(dry_flight, tmp_path):
    """-o under a file (or where nothing can be written): refused at the start; it was a traceback from
    the figure's mkdir, after the GP fit. A folder that does not exist yet is made, as before."""
    d, _ = dry_flight
    (tmp_path / "afile").write_text("x")
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "-o", str(tmp_path / "afile" / "m.png"))
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "m.png: cannot write there" in lines[0], p.stderr
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "-o", str(tmp_path / "new" / "m.png"), "--json")
    assert p.returncode == 0 and (tmp_path / "new" / "m.png").stat().st_size > 1000, p.stderr
    assert [f.name for f in (tmp_path / "new").iterdir()] == ["m.png"]  # the probe is gone


@pytest.mark.parametrize("edit, needle", [
    (lambda h: h.update(grid_size="abc"), "grid_size abc"),
    (lambda h: h.update(grid_size="16"), "grid_size 16: expected an integer"),  # was taken as 16
    (lambda h: h.update(grid_size=16.9), "grid_size 16.9"),                      # was taken as 16
    (lambda h: h.update(grid_size=100000), "grid_size 100000"),  # was a 74.5 GiB allocation
    (lambda h: h.update(model_meta=[1]), "not a gdm-fly flight-log header"),
    (lambda h: h["model_meta"]["env"].update(gp="x"), "a table of GPConfig fields"),
    (lambda h: h["model_meta"]["env"]["gp"].update(bogus=1), "bogus"),
    (lambda h: h["model_meta"]["env"]["gp"].update(beta="x"), "beta"),
    (lambda h: h.update(obstacle_cells=[[99, 1]]), "outside the 16x16 grid"),
    (lambda h: h.update(obstacle_cells=[[-1, 1]]), "outside the 16x16 grid"),  # was silently the far side
    (lambda h: h.update(obstacle_cells=5), "not a gdm-fly flight-log header"),
])
def test_a_malformed_header_is_one_line_exit_2(dry_flight, tmp_path, edit, needle):
    d, _ = dry_flight
    lines = (d / "f.jsonl").read_text().splitlines()
    header = json.loads(lines[0])
    assert header["kind"] == "header"
    edit(header)
    (tmp_path / "bad.jsonl").write_text("\n".join([json.dumps(header), *lines[1:]]) + "\n")
    p = cli("gdm_edge.map_cli", str(tmp_path / "bad.jsonl"), "--json")
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(err) == 1 and "bad.jsonl" in err[0] and needle in err[0], p.stderr


def test_an_output_matplotlib_cannot_write_is_refused_before_the_map(dry_flight, tmp_path):
    d, _ = dry_flight
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "-o", str(tmp_path / "m.txt"))
    assert p.returncode == 2 and "--output" in p.stderr and ".png" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "m.txt").exists()
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "-o", str(tmp_path / "m.svg"), "--json")
    assert p.returncode == 0 and (tmp_path / "m.svg").read_text().lstrip().startswith("<?xml")


def test_a_truth_with_a_null_cell_is_refused_not_a_nan_mse(dry_flight, tmp_path):
    d, field = dry_flight
    bad = field.tolist()
    bad[3][4] = None  # json: null -> NaN in the array; the MSE was NaN, and --json printed invalid JSON
    (tmp_path / "t.json").write_text(json.dumps({"field": bad, "obstacle_cells": []}))
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(tmp_path / "t.json"), "--json")
    assert p.returncode == 2 and "not a finite number" in p.stderr and "t.json" in p.stderr, p.stderr


def test_an_empty_truth_says_gdm_sim_has_not_written_it_yet(dry_flight, tmp_path):
    """gdm-sim reserves --truth-out empty at start-up and writes it as it stops: mapping against it
    before then was 'not a gdm-sim truth file (Expecting value: line 1 column 1 (char 0))'."""
    d, _ = dry_flight
    (tmp_path / "t.json").write_text("")
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(tmp_path / "t.json"), "--json")
    assert p.returncode == 2 and "empty: gdm-sim writes the truth when it stops" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Expecting value" not in p.stderr


def test_a_truth_whose_grid_is_placed_otherwise_than_the_flight_s_is_refused(dry_flight, tmp_path):
    """gdm-sim at --heading 90 flown by gdm-fly at heading 0, or gdm-fly --start-cell 3,3 over a sim whose
    cell (0, 0) is at the take-off point: every sample was scored against another cell's truth, and
    gdm-map printed an MSE without a word. The truth's own placement (its ``mapping``) now checks it."""
    d, field = dry_flight
    recs = [json.loads(ln) for ln in (d / "f.jsonl").read_text().splitlines()]
    placed = next(r for r in recs if r.get("event") == "airborne")["mapping"]

    def mse_with(**change):
        (tmp_path / "t.json").write_text(json.dumps({"field": field.tolist(), "obstacle_cells": [],
                                                     "mapping": {**placed, **change}}))
        return cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(tmp_path / "t.json"), "--json")

    same = mse_with()
    plain = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(d / "truth.json"), "--json")
    assert same.returncode == 0 and json.loads(same.stdout)["mse"] == json.loads(plain.stdout)["mse"], same.stderr
    for change in ({"heading_deg": placed["heading_deg"] + 90.0}, {"cell_size_m": 2 * placed["cell_size_m"]},
                   {"origin_north_m": placed["origin_north_m"] + 3 * placed["cell_size_m"]}):
        p = mse_with(**change)
        last = p.stderr.strip().splitlines()[-1]
        assert p.returncode == 2 and "its grid is not the flight's" in last and "Traceback" not in p.stderr, p.stderr
    # a sample or two in the next cell (the estimate's error at a cell's edge) is no misplacement
    nudged = {**placed, "origin_north_m": placed["origin_north_m"] + 0.3 * placed["cell_size_m"]}
    (tmp_path / "t.json").write_text(json.dumps({"field": field.tolist(), "obstacle_cells": [], "mapping": nudged}))
    assert cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(tmp_path / "t.json"), "--json").returncode == 0


def test_a_truth_another_sim_wrote_is_refused_not_scored(dry_flight, tmp_path):
    """A second gdm-sim on the port, never flown, or the truth of another run (another seed): gdm-map scored
    the flight's map against that sim's plume and printed a wrong MSE without a word. The truth's
    trajectory must have the vehicle in each step's cell at the step's vehicle time."""
    d, field = dry_flight
    recs = [json.loads(ln) for ln in (d / "f.jsonl").read_text().splitlines()]
    placed = next(r for r in recs if r.get("event") == "airborne")["mapping"]
    steps = [r for r in recs if r.get("kind") == "step"]
    assert len(steps) > 20 and all(isinstance(s["t_vehicle_s"], float) for s in steps)

    def flown(positions):  # a 10 Hz trajectory: each step's position from its time to the next step's
        rows = []
        for s, (n, e) in zip(steps, positions):
            for k in range(10):
                rows.append({"t": s["t_vehicle_s"] + k / 10, "north": n, "east": e, "est_north": n, "est_east": e})
        return rows

    def mapped(trajectory):
        (tmp_path / "t.json").write_text(json.dumps({"field": field.tolist(), "obstacle_cells": [],
                                                     "mapping": placed, "trajectory": trajectory}))
        return cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(tmp_path / "t.json"), "--json")

    own = [s["ned"][:2] for s in steps]
    ok = mapped(flown(own))
    plain = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(d / "truth.json"), "--json")
    assert ok.returncode == 0 and json.loads(ok.stdout)["mse"] == json.loads(plain.stdout)["mse"], ok.stderr
    k = len(own) // 5  # a fifth of the steps elsewhere (a lossy link's late estimate): still this flight
    assert mapped(flown([(n + 100.0, e) for n, e in own[:k]] + own[k:])).returncode == 0
    at_home = flown([own[0]] * len(own))  # the sim nobody flew
    later = flown(own[3:] + [own[-1]] * 3)  # the same path three steps later: another run
    short = flown(own)[: 10 * (len(own) // 2)]  # a truth that ends halfway through the flight
    for trajectory in (at_home, later, short):
        p = mapped(trajectory)
        last = p.stderr.strip().splitlines()[-1]
        assert p.returncode == 2 and "is not the truth of this flight" in last and "Traceback" not in p.stderr, p.stderr


def _one_line(p) -> str:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    return lines[0]


def test_an_output_whose_format_needs_another_program_or_is_empty_is_refused_before_the_map(dry_flight, tmp_path):
    """-o m.pgf: matplotlib lists pgf, and gdm-map took it, fitted, then died in savefig with an 84-line
    traceback where LaTeX was missing. -o "" (an unset "$MAP"): it wrote, over, LOG.png (with --json,
    nothing, without a word)."""
    d, _ = dry_flight
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "-o", str(tmp_path / "m.pgf"), "--json")
    line = _one_line(p)
    allowed = line.split("expected", 1)[1]
    assert p.returncode == 2 and "--output" in line and ".png" in allowed and ".pgf" not in allowed, line
    assert not (tmp_path / "m.pgf").exists()
    log = tmp_path / "f.jsonl"
    log.write_text((d / "f.jsonl").read_text())
    (tmp_path / "f.png").write_bytes(b"the old map")
    for extra in ([], ["--json"]):
        p = cli("gdm_edge.map_cli", str(log), "-o", "", *extra)
        assert p.returncode == 2 and "--output" in _one_line(p), p.stderr
    assert (tmp_path / "f.png").read_bytes() == b"the old map"


@pytest.mark.parametrize("value, needle", [
    ("0.5", "field[3][4] = '0.5'"),    # numpy read the string as a number, and the MSE was printed
    (1e160, "field[3][4] = 1e+160"),  # its square: "mse": Infinity, no JSON, exit 0
    (True, "field[3][4] = True"),
])
def test_a_truth_cell_that_is_no_bounded_json_number_is_refused(dry_flight, tmp_path, value, needle):
    d, field = dry_flight
    bad = field.tolist()
    bad[3][4] = value
    (tmp_path / "t.json").write_text(json.dumps({"field": bad, "obstacle_cells": []}))
    p = cli("gdm_edge.map_cli", str(d / "f.jsonl"), "--truth", str(tmp_path / "t.json"), "--json")
    line = _one_line(p)
    assert p.returncode == 2 and "t.json" in line and needle in line and "not a finite number" in line, line


def test_a_truth_of_another_grid_is_named_so_though_its_obstacle_lies_outside_the_flight_s_grid(dry_flight, tmp_path):
    """An 8x8 flight against a 16x16 gdm-sim --obstacle truth: the obstacle check came first and called the
    truth 'not a gdm-sim truth file (obstacle cell [12, 12] outside the 8x8 grid)'."""
    d, field = dry_flight
    header, *rest = (d / "f.jsonl").read_text().splitlines()
    h = json.loads(header)
    h["grid_size"] = 8
    steps = [r for r in map(json.loads, rest) if r["kind"] == "step" and max(r["cell"]) < 8]
    assert any(s["concentration"] is not None for s in steps)
    (tmp_path / "f8.jsonl").write_text("\n".join(map(json.dumps, [h, *steps])) + "\n")
    (tmp_path / "t.json").write_text(json.dumps({"field": field.tolist(), "obstacle_cells": [[12, 12]]}))
    p = cli("gdm_edge.map_cli", str(tmp_path / "f8.jsonl"), "--truth", str(tmp_path / "t.json"), "--json")
    line = _one_line(p)
    assert p.returncode == 2 and "field is (16, 16), the flight's grid is 8x8" in line, line


def test_a_log_cut_inside_its_header_is_named_so(dry_flight, tmp_path):
    d, _ = dry_flight
    header = (d / "f.jsonl").read_text().splitlines()[0]
    for cut in (5, 40, len(header) - 3):
        (tmp_path / "cut.jsonl").write_text(header[:cut])
        p = cli("gdm_edge.map_cli", str(tmp_path / "cut.jsonl"), "--json")
        line = _one_line(p)
        assert p.returncode == 2 and "header line is cut short" in line, line
    (tmp_path / "other.jsonl").write_text('{"kind": "step", "cell": [0, 0]}\n')  # a whole line, no header
    p = cli("gdm_edge.map_cli", str(tmp_path / "other.jsonl"), "--json")
    assert p.returncode == 2 and "no header record: not a gdm-fly log" in _one_line(p)


def test_the_variance_panel_spans_zero_to_the_prior_and_a_small_mse_is_not_printed_as_zero(monkeypatch, tmp_path):
    """The variance's colours were scaled to the map's own range: a map certain everywhere (1e-4 of
    beta^2) showed its least certain cells in the brightest colour. And "MSE 0.000" for an MSE of 8.3e-07."""
    import matplotlib.pyplot as plt

    from gdm_edge import map_cli

    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    var = np.full((4, 4), 1e-4)
    var[0, 0] = 2e-4
    info = {"samples": 16, "unique_cells": 16, "length_scale": 1.0, "mse": 8.27e-07}
    map_cli._plot(str(tmp_path / "m.png"), np.ones((4, 4)), var, 2.25, [{"cell": [0, 0]}], np.ones((4, 4)), info)
    (fig,) = kept
    clims = {ax.get_title(): ax.images[0].get_clim() for ax in fig.axes if ax.images}
    assert clims["GP variance"] == (0.0, 2.25)
    assert clims["GP mean"] == clims["ground truth"] == (0.0, 1.0)
    assert "MSE 8.27e-07" in fig._suptitle.get_text()
    plt.close(fig)
