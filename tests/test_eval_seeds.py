"""eval.seeds: mean and std over training seeds, grouped by encoder, and the quality bar line."""

from eval.seeds import seeds_table


def run(cd):
    return {"mean": {"chamfer_sq": cd * cd, "chamfer_l2": cd, "image_mse": 10 * cd}}


def test_seeds_are_grouped_by_encoder_with_mean_and_std():
    results = {"methods": {"deform_wm[learned]@a": run(0.01), "deform_wm[learned]@b": run(0.03),
                           "random": run(0.05), "noop": run(0.08)}}
    table = seeds_table(results)
    row = next(line for line in table.splitlines() if line.startswith("| deform_wm[learned]"))
    assert "| 2 |" in row and "0.02 ± 0.01" in row  # mean of 0.01 and 0.03, population std 0.01
    assert "learned / random mean CD (mean-L2): 0.400 (meets the bar of <= 0.5); learned / noop: 0.250" in table
    # squared: mean over seeds of 1e-4 and 9e-4 = 5e-4 vs 25e-4
    assert "learned / random mean CD (squared, the paper's form): 0.200 (meets the bar" in table


def test_missing_the_bar_is_said():
    results = {"methods": {"deform_wm[learned]@a": run(0.04), "random": run(0.05)}}
    table = seeds_table(results)
    assert "(mean-L2): 0.800 (misses the bar of <= 0.5)\n" in table  # no noop: no noop ratio
    assert "(squared, the paper's form): 0.640 (misses the bar" in table
