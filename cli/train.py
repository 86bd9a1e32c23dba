"""``lrnav-geo train``: train the reference CNN on a training set, calibrate it, write one model file."""
from __future__ import annotations

import click

from geonav_cli.options import as_options, progress


@click.command(name="train")
@click.argument("dataset", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Model file to write (.lrnav).")
@click.option("--epochs", type=int, default=20, show_default=True, help="Maximum epochs (early stop on the test split).")
@click.option("--optimizer", type=click.Choice(["sdlm", "adam", "sgd"]), default="sdlm", show_default=True,
              help="sdlm: stochastic diagonal Levenberg-Marquardt (per-weight steps); adam; plain sgd.")
@click.option("--batch", type=int, default=64, show_default=True, help="Mini-batch size.")
@click.option("--lr", type=float, default=None, help="Learning rate (default: sdlm 0.01, adam 0.001, sgd 0.01).")
@click.option("--mu", type=float, default=0.1, show_default=True,
              help="SDLM damping: per-weight step lr / (mu + curvature); smaller mu, larger steps.")
@click.option("--lr-decay", type=float, default=0.95, show_default=True, help="Learning-rate factor per epoch.")
@click.option("--patience", type=int, default=6, show_default=True,
              help="Stop after this many epochs without a lower test loss; the best epoch is kept.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of weights, shuffling and Hessian samples.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--threads", type=int, default=2, show_default=True, help="torch CPU threads.")
@click.option("--init", "init_model", type=click.Path(dir_okay=False), default=None,
              help="Start from this model file (fine-tune / resume); classes, bands and patch size must match.")
@click.option("--arch", type=click.Choice(["reference", "wide"]), default="reference", show_default=True,
              help="reference: the thesis's network (6-50-100 units); wide: every layer twice as wide (same "
                   "29 px window, same dense evaluation). --width overrides the factor.")
@click.option("--width", type=float, default=None,
              help="Scale the layer widths of a new network (0.5 halves, 2 doubles; default from --arch).")
@click.option("--augment", type=click.Choice(["dihedral", "none"]), default="dihedral", show_default=True,
              help="dihedral: every batch in one of the 8 flips/quarter turns (exact for nadir imagery).")
@click.option("--jitter", type=float, default=0.0, show_default=True,
              help="Brightness/contrast jitter J: normalised patch * U(1-J, 1+J) + U(-J, J), per pattern.")
@click.option("--photometric", type=float, default=0.3, show_default=True,
              help="Photometric augmentation strength P (0 = off): random gamma, per-band gain, saturation, "
                   "contrast, brightness and noise per pattern, so the model holds up on other areas and sensors "
                   "(the default measured best across areas; costs about 17 % of training speed).")
@click.option("--photometric-colour/--photometric-luminance", "photometric_colour", default=True, show_default=True,
              help="--photometric-luminance leaves out the per-band gain and the saturation change: every band "
                   "gets the same change, so no colour shift is introduced (grey stays grey up to the noise).")
@click.option("--normalise", "normalisation", type=click.Choice(["dataset", "per-image"]), default="dataset",
              show_default=True,
              help="dataset: one band mean/std for all images; per-image: standardise every image by its own "
                   "band statistics (training and classification alike).")
@click.option("--weight-decay", type=float, default=0.0, show_default=True, help="L2 weight decay.")
@click.option("--ema", type=float, default=0.0, show_default=True,
              help="Weight averaging: keep an exponential moving average of the weights with this decay per "
                   "step (e.g. 0.998) and evaluate/save it; 0 = off.")
@click.option("--class-weights", type=click.Choice(["none", "balanced"]), default="none", show_default=True,
              help="balanced: weigh present and absent patterns of every output equally in the loss "
                   "(Method A with rare classes).")
@click.option("--calibration", type=click.Choice(["bayes", "cdf"]), default="bayes", show_default=True,
              help="Calibration fitted on the calibration split at the end.")
@click.option("--prior", default="outside-test", show_default=True,
              help="Bayes prior of the calibration: outside-test (class shares of the train + calibration "
                   "patterns), dataset (all patterns), split (the calibration split's own) or probabilities "
                   "like 0.25 (one per class, comma-separated).")
@click.option("--json", "json_file", type=click.Path(dir_okay=False), default=None,
              help="Also write the training report (history, test metrics) as JSON.")
def command(dataset, output, epochs, optimizer, batch, lr, mu, lr_decay, patience, seed, device, threads,
            init_model, arch, width, augment, jitter, photometric, photometric_colour, normalisation, weight_decay, ema, class_weights,
            calibration, prior, json_file):
    """Train on DATASET (from 'lrnav-geo dataset') and write a calibrated model file.

    \b
      lrnav-geo train ma.npz -o ma.lrnav --epochs 20 --optimizer sdlm --batch 64 --seed 0
      lrnav-geo train sat.npz -o sat.lrnav --init ma.lrnav --epochs 5

    Prints one line per epoch (training loss, test loss, combined test rate, patterns/s), then the
    test-split evaluation table (see 'lrnav-geo evaluate').
    """
    from geonav.errors import InputError
    from geonav.pipeline.outputs import write_json
    from geonav.pipeline.train import TrainConfig
    from geonav.pipeline.train import train_model
    from geonav.pipeline.outputs import refuse_overwrite

    refuse_overwrite({"output": output, "json_file": json_file},
                     {"the training set": dataset, "the initial model (--init)": init_model})
    from geonav_cli.evaluate import render_evaluation

    if width is None:
        width = 2.0 if arch == "wide" else 1.0
    if threads < 1:
        raise InputError(f"--threads {threads} must be >= 1")
    cfg = TrainConfig(epochs=epochs, optimizer=optimizer, batch=batch, lr=lr, mu=mu, lr_decay=lr_decay,
                      patience=patience, seed=seed, device=device, threads=threads, augment=augment, jitter=jitter,
                      weight_decay=weight_decay, ema=ema, class_weights=class_weights, photometric=photometric,
                      photometric_colour=photometric_colour)

    def on_epoch(rec: dict) -> None:
        click.echo(f"epoch {rec['epoch']:>2}/{epochs}  loss {rec['loss']:.4f}  test loss {rec['test_loss']:.4f}  "
                   f"test rate {100 * rec['test_rate']:.1f}%  lr {rec['lr']:.2g}  "
                   f"{rec['patterns_per_s']:,.0f} patterns/s", err=True)

    with progress("train", unit="patterns") as cb:
        res = train_model(dataset, output, config=cfg, init=init_model, width=width, calibration=calibration,
                          prior=prior, normalisation=normalisation, progress=cb, on_epoch=on_epoch)
    stop = f", stopped early after {len(res.history)}" if res.stopped_early else ""
    click.echo(f"wrote {output}: best epoch {res.best_epoch} of {epochs}{stop}, "
               f"{res.patterns_per_s:,.0f} patterns/s, {res.seconds:.0f} s")
    for note in res.notes:
        click.echo(f"note: {as_options(note)}")
    render_evaluation(res.evaluation)
    if json_file:
        write_json(json_file, res.bundle.meta)
        click.echo(f"wrote {json_file}")
