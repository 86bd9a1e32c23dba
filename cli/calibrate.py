"""``lrnav-geo calibrate``: redo the Bayesian calibration of a model on a training set's calibration split."""
from __future__ import annotations

import click


@click.command(name="calibrate")
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("dataset", type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the recalibrated model here (default: update MODEL in place, atomically).")
@click.option("--calibration", "method", type=click.Choice(["bayes", "cdf"]), default=None,
              help="bayes (default): posterior from smoothed class densities; cdf: the thesis's product of CDFs "
                   "(the same option as train --calibration).")
@click.option("--method", "old_method", type=click.Choice(["bayes", "cdf"]), default=None, hidden=True,
              help="Deprecated spelling of --calibration.")
@click.option("--bins", type=int, default=64, show_default=True, help="Lookup-table points over the output range.")
@click.option("--split", type=click.Choice(["calibration", "test", "train", "validation"]), default="calibration",
              show_default=True, help="Split of DATASET to fit on (validation: chips sets only).")
@click.option("--prior", default="outside-test", show_default=True,
              help="Bayes prior: outside-test (class shares of DATASET's train + calibration patterns), dataset "
                   "(all its patterns), split (the fitted split's own frequencies) or probabilities like 0.25.")
@click.option("--max-patterns", type=int, default=None, metavar="N",
              help="Fit on at most N patterns of the split (evenly over the classes, seeded; a chips set: N "
                   "labelled pixels): a few hundred labelled patterns of a new area recalibrate the model for it.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the --max-patterns sample.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def command(model, dataset, output, method, old_method, bins, split, prior, max_patterns, seed, device):
    """Refit the calibration tables of MODEL on DATASET and report ECE / Brier on its test split.

    \b
      lrnav-geo calibrate model.lrnav ma.npz
      lrnav-geo calibrate model.lrnav satellite.npz -o model-sat.lrnav
      lrnav-geo calibrate ma.lrnav atlanta.npz --max-patterns 500 -o ma-atlanta.lrnav

    The table compares ECE and Brier on DATASET's test split before (raw outputs and the model's old
    calibration) and after: with DATASET from another area, that is the ECE of the model on that area
    before and after calibrating it there.
    """
    from geonav.errors import InputError
    from geonav.pipeline.evaluate import calibrate_model
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav_cli.options import deprecated_alias

    if old_method is not None:
        if method is not None and method != old_method:
            raise InputError(f"--method {old_method} and --calibration {method} disagree; give --calibration only")
        deprecated_alias("--method", "--calibration")
        method = old_method
    method = method or "bayes"

    refuse_overwrite({"output": output}, {"the training set": dataset})

    bundle, before, after = calibrate_model(model, dataset, output=output, method=method, bins=bins,
                                            split=split, device=device, prior=prior,
                                            max_patterns=max_patterns, seed=seed)
    target = output or model
    unit = "pixels" if after is not None and after.unit == "pixels" or bundle.meta.get("calibration", {}).get("pixels") \
        else "patterns"
    click.echo(f"calibrated {target} on the {split} split of {dataset} ({bundle.calibration.n_samples} {unit}, "
               f"{method}); prior " + ", ".join(f"{n} {p:.3f}" for n, p in zip(bundle.class_names, bundle.calibration.prior)))
    if after is not None:
        from geonav_cli.options import echo_table
        rows = []
        for k, name in enumerate(bundle.class_names):
            old = "-" if before.ece is None else f"{before.ece[k]:.4f}"
            rows.append([name, f"{before.ece_raw[k]:.4f}", old, f"{after.ece[k]:.4f}", f"{before.brier_raw[k]:.4f}",
                         f"{after.brier[k]:.4f}"])
        echo_table(["class", "ECE raw", "ECE old cal", "ECE new cal", "Brier raw", "Brier new cal"], rows,
                   title=f"test split ({after.report.n_patterns} {unit})")
