"""research compare: the paired difference of two runs and its interval over objects."""
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from research.compare_runs import compare, main


def write_run(folder, errors, objects, split="test", method="sacpose"):
    folder.mkdir(parents=True, exist_ok=True)
    n = len(errors)
    pq.write_table(pa.table({"split": [split] * n, "method": [method] * n, "pair_id": list(range(n)),
                             "object_id": list(objects), "error_deg": [float(e) for e in errors]}),
                   folder / "predictions.parquet")
    return folder


def test_a_shift_is_measured_and_its_interval_holds_it(tmp_path):
    rng = np.random.default_rng(0)
    objects = np.repeat([f"o{i}" for i in range(40)], 12)  # 40 objects, 12 pairs each
    base = rng.uniform(0, 120, len(objects))
    other = base + 3.0 + rng.normal(0, 5, len(objects))  # 3 deg worse on average
    (row,) = compare(write_run(tmp_path / "a", base, objects), write_run(tmp_path / "b", other, objects))
    assert (row.split, row.pairs, row.objects) == ("test", 480, 40)
    assert row.mean_difference_deg == pytest.approx(np.mean(other - base))
    assert row.low_deg < row.mean_difference_deg < row.high_deg and row.low_deg > 0  # told apart from 0
    assert row.other_mae_deg - row.base_mae_deg == pytest.approx(row.mean_difference_deg)


def test_an_object_level_difference_widens_the_interval(tmp_path):
    """The same per-pair shifts, once spread evenly and once all on a few objects: resampling objects
    must see that the second is far less certain."""
    objects = np.repeat([f"o{i}" for i in range(30)], 10)
    base = np.full(len(objects), 50.0)
    even = base + 2.0
    lumped = base + np.where(np.isin(objects, ["o0", "o1", "o2"]), 20.0, 0.0)  # the same mean, 2 deg
    a = write_run(tmp_path / "a", base, objects)
    (spread,), (clustered,) = compare(a, write_run(tmp_path / "b", even, objects)), \
        compare(a, write_run(tmp_path / "c", lumped, objects))
    assert spread.mean_difference_deg == pytest.approx(clustered.mean_difference_deg)
    assert spread.high_deg - spread.low_deg < 1e-9  # every object moved alike
    assert clustered.low_deg < 1.0 and clustered.high_deg > 3.0


def test_runs_of_different_packs_or_methods_are_refused(tmp_path, capsys):
    objects = ["a", "a", "b", "b"]
    base = write_run(tmp_path / "a", [10, 20, 30, 40], objects)
    with pytest.raises(ValueError, match="different objects"):
        compare(base, write_run(tmp_path / "b", [10, 20, 30, 40], ["a", "b", "b", "a"]))
    with pytest.raises(ValueError, match="no predictions of method 'sacpose'"):
        compare(base, write_run(tmp_path / "c", [1, 2, 3, 4], objects, method="sift"))
    with pytest.raises(FileNotFoundError, match="predictions.parquet"):
        compare(base, tmp_path / "missing")
    assert main([str(base), str(base), "--json", str(tmp_path / "out.json")]) == 0
    assert "+0.00 [+0.00, +0.00]" in capsys.readouterr().out


def test_a_model_against_a_baseline_of_the_same_run(tmp_path):
    objects = np.repeat([f"o{i}" for i in range(20)], 6)
    rng = np.random.default_rng(1)
    model = rng.uniform(0, 60, len(objects))
    baseline = model + 20.0 + rng.normal(0, 4, len(objects))  # the baseline 20 deg worse on the same pairs
    n = len(objects)
    folder = tmp_path / "run"
    folder.mkdir()
    pq.write_table(pa.table({"split": ["dev"] * 2 * n, "method": ["sacpose"] * n + ["canonical"] * n,
                             "pair_id": list(range(n)) * 2, "object_id": list(objects) * 2,
                             "error_deg": [float(e) for e in np.concatenate([model, baseline])]}),
                   folder / "predictions.parquet")
    (row,) = compare(folder, folder, base_method="canonical")
    assert row.mean_difference_deg == pytest.approx(np.mean(model - baseline))
    assert row.high_deg < -15.0 and row.low_deg > -25.0
    (same,) = compare(folder, folder)  # without it: the run against itself
    assert same.mean_difference_deg == 0.0


def test_the_command_compares_the_sets_two_packs_share_and_names_the_others(tmp_path, capsys):
    objects = ["a", "a", "b", "b"]
    base = write_run(tmp_path / "a", [10, 20, 30, 40], objects)
    other = write_run(tmp_path / "b", [12, 22, 32, 42], objects)
    for run, val_objects in ((base, objects), (other, ["c", "c", "d", "d"])):  # another pack's validation objects
        table = pq.read_table(run / "predictions.parquet")
        val = pa.table({"split": ["val"] * 4, "method": ["sacpose"] * 4, "pair_id": list(range(4)),
                        "object_id": val_objects, "error_deg": [5.0, 6.0, 7.0, 8.0]})
        pq.write_table(pa.concat_tables([table, val]), run / "predictions.parquet")
    with pytest.raises(ValueError, match="different objects"):
        compare(base, other)
    skipped = []
    (row,) = compare(base, other, skipped=skipped)
    assert (row.split, row.mean_difference_deg, skipped) == ("test", pytest.approx(2.0), ["val"])
    assert main([str(base), str(other)]) == 0
    out = capsys.readouterr().out
    assert "+2.00" in out and "val            not compared" in out
