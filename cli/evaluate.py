"""``lrnav-geo evaluate``: the thesis's metrics of a model on one split of a training set."""
from __future__ import annotations

import click

from geonav_cli.options import echo_table


def _pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.1f}%"


def _num(v) -> str:
    return "-" if v is None or v != v else f"{v:.4f}"


def render_evaluation(ev, *, title: str | None = None) -> None:
    """Print an :class:`~geonav.pipeline.evaluate.Evaluation` as the thesis's Table 1 (+ calibration)."""
    r = ev.report
    after = ev.ece is not None
    headers = ["class", "share", "rate", "balanced", "precision", "recall", "IoU", "ECE raw", "Brier raw"]
    if after:
        headers += ["ECE cal", "Brier cal", "|p-prior|"]
    rows = []
    for k, name in enumerate(r.class_names):
        row = [name, _pct(r.frequency[k]), _pct(r.rate[k]), _pct(r.class_balanced_accuracy[k]), _pct(r.precision[k]),
               _pct(r.recall[k]), _pct(r.iou[k]), _num(ev.ece_raw[k]), _num(ev.brier_raw[k])]
        if after:
            row += [_num(ev.ece[k]), _num(ev.brier[k]), _num(ev.mean_abs_from_prior[k])]
        rows.append(row)
    echo_table(headers, rows, title=title or (f"{ev.split} chips: {r.n_patterns:,} labelled pixels" if ev.unit == "pixels" else
                                         f"{ev.split} split: {r.n_patterns} patterns, Method {r.method}"))
    click.echo(f"combined classification rate (every class right): {_pct(r.combined_rate)}")
    click.echo(f"balanced accuracy: {_pct(r.balanced_accuracy)}"
               + (" (mean recall of the confusion matrix)" if r.method == "B" else " (mean over classes)"))
    if r.confusion is not None:
        labels = r.confusion_labels
        echo_table(["true \\ predicted"] + labels, [[labels[i]] + row for i, row in enumerate(r.confusion)],
                   title="confusion matrix (rows: true class, columns: predicted)")
    if not after:
        click.echo("the model is not calibrated; run 'lrnav-geo calibrate MODEL DATASET'")


@click.command(name="evaluate")
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("dataset", type=click.Path(dir_okay=False))
@click.option("--split", type=click.Choice(["test", "calibration", "train", "validation"]), default="test",
              show_default=True, help="Which split of DATASET to evaluate on (validation: chips sets only).")
@click.option("--json", "json_file", type=click.Path(dir_okay=False), default=None,
              help="Also write every metric to this JSON file.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def command(model, dataset, split, json_file, device):
    """Evaluate MODEL on a split of DATASET (a training set from 'lrnav-geo dataset').

    \b
      lrnav-geo evaluate model.lrnav ma.npz --split test --json eval.json

    Per class: share of patterns with the class present, classification rate (sign of output vs
    target), balanced accuracy, precision, recall, IoU; the combined rate (a pattern counts only if
    every class is right); the confusion matrix for Method B; expected calibration error and Brier
    score before (raw output mapped linearly to [0, 1]) and after calibration.
    """
    from geonav.pipeline.outputs import write_json
    from geonav.pipeline.evaluate import evaluate_model
    from geonav.pipeline.outputs import refuse_overwrite

    refuse_overwrite({"json_file": json_file}, {"the model": model, "the training set": dataset})

    ev = evaluate_model(model, dataset, split=split, device=device)
    render_evaluation(ev)
    if json_file:
        write_json(json_file, ev.to_dict())
        click.echo(f"wrote {json_file}")
