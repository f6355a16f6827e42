"""``fourbar bench``: the scaling benchmark in quick mode, its table and its JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.bench.scaling import affine_fit, loglog_slope
from pipeline.cli import main


def test_loglog_slope_and_affine_fit_recover_known_laws():
    n = np.array([10.0, 30, 100, 300, 1000])
    assert loglog_slope(n, 3e-6 * n**1.5) == pytest.approx(1.5)
    a, b, dev = affine_fit(n, 2e-3 + 5e-6 * n)
    assert (a, b) == (pytest.approx(2e-3), pytest.approx(5e-6)) and dev < 1e-9


@pytest.fixture(scope="module")
def scaling_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    code = main(["bench", "scaling", "--quick", "--json", str(path)])
    return code, json.loads(path.read_text())


def test_quick_scaling_bench_writes_every_line_with_its_numbers(scaling_run, capsys):
    code, data = scaling_run
    assert code == 0
    assert data["quick"] is True and data["machine"]["cpus"] >= 1
    sc = data["benchmarks"]["scaling"]
    lines = {x["name"]: x for x in sc["lines"]}
    for op in ("closest pose", "evolution iteration"):
        for n in (10, 100, 1000):
            x = lines[f"{op}: {n} poses"]
            assert x["unit"] == "µs/pose" and x["project"] > 0
            assert x["ratio"] == pytest.approx(x["baseline"] / x["project"])
        # the total cost grows with the number of poses, and no faster than quadratically
        tot = [lines[f"{op}: {n} poses"]["project"] * n for n in (10, 100, 1000)]
        assert tot[0] < tot[2]
        slope = lines[f"{op}: log-log slope 100–1000"]["project"]
        assert 0.0 < slope < 2.0
    for name in ("processes", "dask LocalCluster"):
        x = next(v for k, v in lines.items() if k.endswith(f"{name}, 2 workers"))
        assert x["baseline_name"] == "1 worker" and x["ratio"] > 0
        assert x["note"] == "same four-bar as serial"


def test_unknown_benchmark_is_an_input_error(capsys):
    assert main(["bench", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and "scaling" in err and len(err.strip().splitlines()) == 1
