"""``lrnav-geo train``: train a network on a training set, calibrate it, write one model file.

A chips set (``dataset --method chips``) trains the context network; a Method A / B patch set trains the
thesis's reference network (``--arch reference``, or ``wide``)."""
from __future__ import annotations

import click

from geonav_cli.options import as_options, progress


@click.command(name="train")
@click.argument("dataset", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Model file to write (.lrnav).")
@click.option("--arch", type=click.Choice(["auto", "context", "reference", "wide"]), default="auto", show_default=True,
              help="auto: the context network for a chips set, the reference network for a patch set; context: the "
                   "U-Net that labels every pixel from ~100 m of context; reference: the thesis's network "
                   "(6-50-100 units, 29 px window); wide: the reference with every layer twice as wide.")
@click.option("--epochs", type=int, default=None, help="Maximum epochs (default: reference 20, context 25 of 40 steps; early "
                                                       "stop on the test split / validation chips).")
@click.option("--optimizer", type=click.Choice(["sdlm", "adam", "sgd"]), default="sdlm", show_default=True,
              help="Reference network: sdlm (stochastic diagonal Levenberg-Marquardt), adam or plain sgd. "
                   "The context network always uses AdamW with a one-cycle schedule.")
@click.option("--batch", type=int, default=None, help="Mini-batch size (default: reference 64 patches, context 8 crops).")
@click.option("--lr", type=float, default=None, help="Learning rate (default: sdlm 0.01, adam 0.001, sgd 0.01; "
                                                     "context 0.003 peak of the one-cycle schedule).")
@click.option("--mu", type=float, default=0.1, show_default=True,
              help="SDLM damping: per-weight step lr / (mu + curvature); smaller mu, larger steps.")
@click.option("--lr-decay", type=float, default=0.95, show_default=True, help="Reference: learning-rate factor per epoch.")
@click.option("--patience", type=int, default=None,
              help="Stop after this many epochs without improvement; the best epoch is kept (default: reference 6, "
                   "on the test loss; context 8, on the validation chips' balanced accuracy).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of weights, shuffling and augmentation.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--threads", type=int, default=2, show_default=True, help="torch CPU threads.")
@click.option("--init", "init_model", type=click.Path(dir_okay=False), default=None,
              help="Start from this model file (fine-tune / resume); classes, bands (and patch size) must match.")
@click.option("--width", type=float, default=None,
              help="Reference: scale the layer widths of a new network (0.5 halves, 2 doubles; default from --arch).")
@click.option("--widths", default=None, metavar="W1,W2,...",
              help="Context: channels per level of a new network (default 16,32,64,128: a 103 px receptive field).")
@click.option("--crop-px", type=int, default=128, show_default=True,
              help="Context: side of the random crops of the chips each step trains on.")
@click.option("--steps-per-epoch", type=int, default=40, show_default=True,
              help="Context: training steps between two validations.")
@click.option("--loss", type=click.Choice(["balanced", "sqrt", "plain", "focal"]), default="balanced", show_default=True,
              help="Context: cross-entropy with every class weighing the same in total (balanced), the square root "
                   "of those weights (sqrt), every pixel alike (plain), or balanced with the focal term (focal).")
@click.option("--area-balance/--no-area-balance", default=True, show_default=True,
              help="Context: draw the crops of every batch evenly over the set's areas, so a large area does not "
                   "drown a small one.")
@click.option("--time-budget", "time_budget_min", type=float, default=None, metavar="MIN",
              help="Context: stop after this many minutes of training (the best epoch so far is kept).")
@click.option("--augment", type=click.Choice(["dihedral", "none"]), default="dihedral", show_default=True,
              help="dihedral: every pattern / crop in one of the 8 flips/quarter turns (exact for nadir imagery).")
@click.option("--jitter", type=float, default=0.0, show_default=True,
              help="Reference: brightness/contrast jitter J: normalised patch * U(1-J, 1+J) + U(-J, J), per pattern.")
@click.option("--photometric", type=float, default=0.3, show_default=True,
              help="Photometric augmentation strength P (0 = off): random gamma, per-band gain, saturation, "
                   "contrast, brightness and noise per pattern, so the model holds up on other areas and sensors "
                   "(the default measured best across areas).")
@click.option("--photometric-colour/--photometric-luminance", "photometric_colour", default=True, show_default=True,
              help="Reference: --photometric-luminance leaves out the per-band gain and the saturation change: every "
                   "band gets the same change, so no colour shift is introduced (grey stays grey up to the noise).")
@click.option("--normalise", "normalisation", type=click.Choice(["dataset", "per-image"]), default=None,
              help="dataset: one band mean/std for all images; per-image: standardise every image by its own "
                   "band statistics (training and classification alike). Default: reference dataset, context "
                   "per-image.")
@click.option("--weight-decay", type=float, default=None,
              help="Weight decay (default: reference 0, context 0.0001 decoupled, AdamW).")
@click.option("--ema", type=float, default=0.0, show_default=True,
              help="Reference: weight averaging: keep an exponential moving average of the weights with this decay "
                   "per step (e.g. 0.998) and evaluate/save it; 0 = off.")
@click.option("--class-weights", type=click.Choice(["none", "balanced"]), default="none", show_default=True,
              help="Reference: balanced: weigh present and absent patterns of every output equally in the loss "
                   "(Method A with rare classes).")
@click.option("--calibration", type=click.Choice(["bayes", "cdf"]), default="bayes", show_default=True,
              help="Calibration fitted on the calibration split at the end.")
@click.option("--prior", default="outside-test", show_default=True,
              help="Bayes prior of the calibration: outside-test (class shares of the train + calibration "
                   "patterns or pixels), dataset (all of them), split (the calibration split's own) or "
                   "probabilities like 0.25 (one per class, comma-separated).")
@click.option("--json", "json_file", type=click.Path(dir_okay=False), default=None,
              help="Also write the training report (history, test metrics) as JSON.")
def command(dataset, output, arch, epochs, optimizer, batch, lr, mu, lr_decay, patience, seed, device, threads,
            init_model, width, widths, crop_px, steps_per_epoch, loss, area_balance, time_budget_min, augment, jitter,
            photometric, photometric_colour, normalisation, weight_decay, ema, class_weights, calibration, prior,
            json_file):
    """Train on DATASET (from 'lrnav-geo dataset') and write a calibrated model file.

    \b
      lrnav-geo train chips.lrchips -o model.lrnav                  # context network (dense labels)
      lrnav-geo train ma.npz -o ma.lrnav --epochs 20 --seed 0       # reference network (patches)
      lrnav-geo train sat.npz -o sat.lrnav --init ma.lrnav --epochs 5

    Prints one line per epoch, then the evaluation table of the test split (see 'lrnav-geo evaluate').
    """
    from geonav.errors import InputError
    from geonav.pipeline.outputs import refuse_overwrite, write_json
    from geonav.pipeline.train import dataset_kind

    refuse_overwrite({"output": output, "json_file": json_file},
                     {"the training set": dataset, "the initial model (--init)": init_model})
    from geonav_cli.evaluate import render_evaluation

    if threads < 1:
        raise InputError(f"--threads {threads} must be >= 1")
    kind = dataset_kind(dataset)
    if arch == "auto":
        arch = "context" if kind == "chips" else "reference"
    if arch == "context" and kind != "chips":
        raise InputError(f"--arch context learns from dense labels, but {dataset} is a patch set; build a chips set: "
                         f"lrnav-geo dataset IMAGE LABELS --method chips --background other -o chips.lrchips")
    if arch != "context" and kind == "chips":
        raise InputError(f"--arch {arch}: the reference network learns from patches, but {dataset} is a chips set; "
                         f"build a patch set with 'lrnav-geo dataset ... --method B', or train the context network "
                         f"(--arch context)")
    if arch == "context":
        res = _train_context(dataset, output, epochs, batch, lr, patience, seed, device, threads, init_model, widths,
                             crop_px, steps_per_epoch, loss, area_balance, time_budget_min, augment, photometric,
                             normalisation, weight_decay, calibration, prior)
    else:
        res = _train_reference(dataset, output, arch, epochs, optimizer, batch, lr, mu, lr_decay, patience, seed,
                               device, threads, init_model, width, augment, jitter, photometric, photometric_colour,
                               normalisation, weight_decay, ema, class_weights, calibration, prior)
    for note in res.notes:
        click.echo(f"note: {as_options(note)}")
    render_evaluation(res.evaluation)
    if json_file:
        write_json(json_file, res.bundle.meta)
        click.echo(f"wrote {json_file}")


def _train_reference(dataset, output, arch, epochs, optimizer, batch, lr, mu, lr_decay, patience, seed, device,
                     threads, init_model, width, augment, jitter, photometric, photometric_colour, normalisation,
                     weight_decay, ema, class_weights, calibration, prior):
    from geonav.pipeline.train import TrainConfig, train_model
    if width is None:
        width = 2.0 if arch == "wide" else 1.0
    epochs = 20 if epochs is None else epochs
    cfg = TrainConfig(epochs=epochs, optimizer=optimizer, batch=64 if batch is None else batch, lr=lr, mu=mu,
                      lr_decay=lr_decay, patience=6 if patience is None else patience, seed=seed, device=device,
                      threads=threads, augment=augment, jitter=jitter,
                      weight_decay=0.0 if weight_decay is None else weight_decay, ema=ema,
                      class_weights=class_weights, photometric=photometric, photometric_colour=photometric_colour)

    def on_epoch(rec: dict) -> None:
        click.echo(f"epoch {rec['epoch']:>2}/{epochs}  loss {rec['loss']:.4f}  test loss {rec['test_loss']:.4f}  "
                   f"test rate {100 * rec['test_rate']:.1f}%  lr {rec['lr']:.2g}  "
                   f"{rec['patterns_per_s']:,.0f} patterns/s", err=True)

    with progress("train", unit="patterns") as cb:
        res = train_model(dataset, output, config=cfg, init=init_model, width=width, calibration=calibration,
                          prior=prior, normalisation=normalisation or "dataset", progress=cb, on_epoch=on_epoch)
    stop = f", stopped early after {len(res.history)}" if res.stopped_early else ""
    click.echo(f"wrote {output}: reference network, best epoch {res.best_epoch} of {epochs}{stop}, "
               f"{res.patterns_per_s:,.0f} patterns/s, {res.seconds:.0f} s")
    return res


def _train_context(dataset, output, epochs, batch, lr, patience, seed, device, threads, init_model, widths,
                   crop_px, steps_per_epoch, loss, area_balance, time_budget_min, augment, photometric,
                   normalisation, weight_decay, calibration, prior):
    from geonav.errors import InputError
    from geonav.pipeline.train import ChipTrainConfig, train_context_model
    w = None
    if widths:
        try:
            w = tuple(int(v) for v in widths.split(","))
        except ValueError:
            raise InputError(f"--widths {widths!r} is not a list of channel counts; use e.g. --widths 16,32,64,128") from None
    d = ChipTrainConfig()
    cfg = ChipTrainConfig(epochs=d.epochs if epochs is None else epochs, steps_per_epoch=steps_per_epoch,
                          batch=d.batch if batch is None else batch, crop_px=crop_px, lr=d.lr if lr is None else lr,
                          weight_decay=d.weight_decay if weight_decay is None else weight_decay,
                          patience=d.patience if patience is None else patience, seed=seed, device=device,
                          threads=threads, augment=augment, photometric=photometric, loss=loss,
                          area_balance=area_balance,
                          time_budget_s=None if time_budget_min is None else 60.0 * time_budget_min)

    def on_epoch(rec: dict) -> None:
        click.echo(f"epoch {rec['epoch']:>2}/{cfg.epochs}  loss {rec['loss']:.4f}  validation balanced accuracy "
                   f"{100 * rec['val_balanced_accuracy']:.1f}%  lr {rec['lr']:.2g}  {rec['pixels_per_s']:,.0f} px/s",
                   err=True)

    with progress("train", unit="steps") as cb:
        res = train_context_model(dataset, output, config=cfg, init=init_model, widths=w, calibration=calibration,
                                  prior=prior, normalisation=normalisation or "per-image", progress=cb,
                                  on_epoch=on_epoch)
    stop = f", stopped early after {len(res.history)}" if res.stopped_early else ""
    click.echo(f"wrote {output}: context network, best epoch {res.best_epoch} of {cfg.epochs}{stop}, "
               f"{res.patterns_per_s:,.0f} training px/s, {res.seconds:.0f} s")
    return res
