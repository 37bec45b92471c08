"""The specification of a sweep and the sampling of its cars (cosim/studies/sweep/spec.py)."""


import numpy as np
import pytest

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.studies.sweep import SweepSpec, generate_samples


@pytest.mark.parametrize("args, message", [
    (["--spread", "plant.J1=10"], "in percent"),
    (["--spread", "plant.J1=ten%"], "is not a number"),
    (["--spread", "plant.J1=0%"], "> 0%"),
    (["--spread", "plant.J1=150%"], "<= 100%"),
    (["--spread", "plant.J1=100%"], "outside the declared range"),
    (["--spread", "plant.J9=10%"], "no parameter 'plant.J9'"),
    (["--spread", "plant.h_max=10%"], "not a car-to-car parameter"),
    (["--spread", "driver.Kp=10%"], "not a car-to-car parameter"),
    (["--spread", "J1=10%"], "is not INSTANCE.NAME"),
    (["--spread", "plant.J1"], "INSTANCE.NAME=PERCENT%"),
    (["--spread", "plant.J1=10%", "--spread", "plant.J1=5%"], "spread twice"),
    (["--spread", "tire.K_tire_park=10%"], "add --cosim"),
    (["--spread", "plant.F_c=10%"], "add --cosim"),
    (["--spread", "plant.J1=10%", "--stop-time", "1"], "give cosim"),
    (["--spread", "plant.J1=10%", "--param", "plant.J1=-1"], "out of range"),
    (["--spread", "plant.J1=10%", "--param", "controller.Ts=1e-3"], "only plant and tire"),
    (["--spread", "plant.J1=10%", "--samples", "0"], "--samples 0 must be >= 1"),
    (["--spread", "plant.J1=10%", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers"),
    ([], "at least one --spread"),
])
def test_bad_sweep_options_are_one_line_usage_errors(args, message, capsys, tmp_path):
    status = main(["sweep", "--controller", "3", *args, "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("eps-cosim: error: ") and err.count("\n") == 1, err
    assert message in err
    assert not (tmp_path / "never").exists()


def test_the_controller_is_required(capsys):
    assert main(["sweep", "--spread", "plant.J1=10%"]) == 2
    assert "--controller N" in capsys.readouterr().err


def test_spec_is_canonical_and_nominal_values_can_be_given():
    one = SweepSpec.create(TABLE_IV[4], [("plant", "C2", 0.2), ("plant", "J1", 0.1)], params={"plant": {"J1": 0.05}})
    two = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.2}, params={"plant": {"J1": 0.05}})
    assert one == two and one.targets == ("plant.J1", "plant.C2")
    assert one.spreads[0].nominal == 0.05 and one.spreads[1].nominal == 1.35
    assert one.identity() == two.identity()
    assert SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, seed=1).identity() != one.identity()


@pytest.mark.parametrize("method", ["mc", "lhs"])
def test_samples_are_reproducible_and_inside_the_spread(method):
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3, "plant.K": 0.05}, samples=50, seed=3,
                            method=method)
    values = generate_samples(spec)
    assert values.shape == (50, 3)
    np.testing.assert_array_equal(values, generate_samples(spec))
    other = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3, "plant.K": 0.05}, samples=50, seed=4,
                             method=method)
    assert not np.any(values == generate_samples(other))
    for j, s in enumerate(spec.spreads):
        assert np.all((values[:, j] >= s.low) & (values[:, j] <= s.high))
        # the draws fill the range, not just its middle
        assert values[:, j].min() < s.nominal * (1 - 0.8 * s.fraction)
        assert values[:, j].max() > s.nominal * (1 + 0.8 * s.fraction)
        if method == "lhs":
            # Latin hypercube: exactly one sample in each of the N equal strata of every parameter
            strata = np.floor(50 * (values[:, j] - s.low) / (s.high - s.low)).astype(int)
            assert sorted(strata) == list(range(50))


def test_monte_carlo_sample_i_does_not_depend_on_the_number_of_samples():
    small = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3}, samples=5, method="mc")
    large = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3}, samples=12, method="mc")
    np.testing.assert_array_equal(generate_samples(small), generate_samples(large)[:5])
    assert small.identity() == large.identity()  # so a Monte Carlo sweep can be extended


@pytest.mark.parametrize("method", ["mc", "lhs"])
def test_samples_drawn_by_index_equal_the_whole_design_drawn_at_once(method):
    """The values of any samples asked for are those of numpy's / scipy's draw of the whole design."""
    from scipy.stats import qmc

    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3, "plant.K": 0.05}, samples=37, seed=9,
                            method=method)
    rng = np.random.default_rng(9)
    unit = rng.random((37, 3)) if method == "mc" else qmc.LatinHypercube(d=3, rng=rng).random(37)
    nominal = np.array([s.nominal for s in spec.spreads])
    fraction = np.array([s.fraction for s in spec.spreads])
    whole = nominal * (1.0 + fraction * (2.0 * unit - 1.0))
    np.testing.assert_array_equal(generate_samples(spec), whole)
    picked = [36, 0, 5, 6, 7, 20]
    np.testing.assert_array_equal(generate_samples(spec, picked), whole[picked])


def test_a_monte_carlo_sample_costs_nothing_for_the_samples_not_drawn():
    """10**12 cars: drawing all of them would need 16 TB; the last one alone is drawn directly."""
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3}, samples=10**12, method="mc", seed=4)
    last = generate_samples(spec, [10**12 - 1])
    rng = np.random.default_rng(4)
    rng.bit_generator.advance(2 * (10**12 - 1))
    s = spec.spreads
    expected = [s[j].nominal * (1.0 + s[j].fraction * (2.0 * u - 1.0)) for j, u in enumerate(rng.random(2))]
    np.testing.assert_array_equal(last[0], expected)


def test_a_co_simulation_stop_time_beyond_the_step_limit_is_refused_before_anything_runs(capsys, tmp_path):
    status = main(["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--cosim", "--stop-time", "1e308",
                   "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1, err
    assert "--stop-time 1e+308" in err and "at most 1e+08" in err
    assert not (tmp_path / "never").exists()


def test_a_binary_samples_file_is_named_on_resume(capsys, tmp_path):
    args = ["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "2", "--quiet",
            "--out", str(tmp_path / "s")]
    assert main(args) == 0
    capsys.readouterr()
    (tmp_path / "s" / "samples.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" + bytes(range(256)))
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "samples.csv is not a text CSV file (byte 0 is not UTF-8)" in err, err
