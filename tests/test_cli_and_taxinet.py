import json

import numpy as np
import pytest
from typer.testing import CliRunner

from rovercore import __version__
from rovercore.cases import taxinet
from rovercore.cli import app

runner = CliRunner()


def test_help_and_version():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0 and "taxinet" in r.output
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output


def test_taxinet_json_small_grid():
    r = runner.invoke(app, ["taxinet", "--grid", "41,41", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["safe"] == (out["value_x0"] > 0)
    assert out["grid"]["shape"] == [41, 41] and out["exact"] is True


def test_taxinet_bad_option_is_a_clear_error():
    r = runner.invoke(app, ["taxinet", "--bounds", "1.0"])
    assert r.exit_code != 0 and "--bounds must be 2" in r.output
    r = runner.invoke(app, ["taxinet", "--bounds", "-1,0.05", "--grid", "21,21"])
    assert r.exit_code == 2 and "must be >= 0" in r.output


def test_2d_reduction_agrees_with_3d():
    base = dict(bound=(2.0, 0.1), progress=False)
    v2 = taxinet.run(taxinet.TaxiNetConfig(grid=(51, 41), **base))["value_x0"]
    # 3-D grid: same p_x, theta resolution; p_y is irrelevant away from its boundary
    v3 = taxinet.run(taxinet.TaxiNetConfig(grid=(51, 11, 41), **base))["value_x0"]
    assert v3 == pytest.approx(v2, abs=1e-3)


def test_larger_error_lowers_value():
    vals = [taxinet.run(taxinet.TaxiNetConfig(grid=(41, 41), bound=(e, e / 20), progress=False))["value_x0"]
            for e in (0.5, 2.0, 6.0)]
    assert vals[0] >= vals[1] >= vals[2]
    assert vals[2] < vals[0]
