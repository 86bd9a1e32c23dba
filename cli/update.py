"""``lrnav-geo update``: fine-tune a model from new labels, keeping a pattern memory; recalibrate; report."""
from __future__ import annotations

import click

from geonav_cli.options import class_options, echo_table


@click.command(name="update")
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("labels", required=False, type=click.Path(dir_okay=False))
@click.option("--image", required=True, type=click.Path(dir_okay=False), help="The image the new labels belong to.")
@class_options
@click.option("--crs", "raster_crs", default=None, help="CRS to assume for an image with none (e.g. EPSG:32633).")
@click.option("--background", default=None, metavar="NAME",
              help="Method B models: centres no label covers are class NAME (as in 'dataset').")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="New model file (.lrnav).")
@click.option("--memory", "memory", default=None, type=click.Path(dir_okay=False),
              help="Pattern memory file (.npz) of this model's lineage; created if missing, updated in place.")
@click.option("--memory-out", default=None, type=click.Path(dir_okay=False),
              help="Write the updated memory here instead of over --memory.")
@click.option("--add-classes", is_flag=True, help="Accept label classes the model lacks: add them as new outputs.")
@click.option("--count", type=int, default=4000, show_default=True, help="Patterns cut from the new labels.")
@click.option("--split", "split_text", default="blocks:64", show_default=True,
              help="Train/test/calibration split of the new labels (as in 'dataset').")
@click.option("--short-per-class", type=int, default=500, show_default=True,
              help="A new memory's short-term ring size per class.")
@click.option("--long-per-class", type=int, default=500, show_default=True,
              help="A new memory's long-term reservoir size per class.")
@click.option("--per-class", type=int, default=300, show_default=True,
              help="Memory patterns drawn per class for fine-tuning (balanced).")
@click.option("--epochs", type=int, default=3, show_default=True, help="Fine-tuning epochs (early stop on the new test part).")
@click.option("--optimizer", type=click.Choice(["adam", "sdlm", "sgd"]), default="adam", show_default=True)
@click.option("--lr", type=float, default=None, help="Learning rate (default: adam 0.001).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--json", "json_file", type=click.Path(dir_okay=False), default=None,
              help="Also write the before/after rates as JSON.")
def command(model, labels, image, labels_crs, class_field, classes, label_files, buffer_m, buffer_field, all_touched,
            raster_crs, background, output, memory, memory_out, add_classes, count, split_text, short_per_class,
            long_per_class, per_class, epochs, optimizer, lr, seed, device, json_file):
    """Fine-tune MODEL on new LABELS of --image; keep a balanced memory; recalibrate.

    \b
      lrnav-geo update ma.lrnav survey.gpkg --image 22978945_15.tif --class-field class \\
        --classes 1=building --background other -o ma2.lrnav --memory robot_memory.npz

    Prints the rates (per class, combined, balanced accuracy) before and after on the new labels'
    held-out part and on the patterns the memory held before this update.
    """
    from geonav.errors import InputError
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.train import TrainConfig
    from geonav.pipeline.dataset import ClassOptions
    from geonav.pipeline.update import UpdateConfig, update_model

    if labels is None and not label_files:
        raise InputError(f"no labels for {image}: pass LABELS (vector file or masks GeoTIFF) or --label NAME=FILE")
    refuse_overwrite({"output": output}, {"the model": [model], "the image": [image], "the labels": [labels]})
    opts = ClassOptions(class_field=class_field, classes=classes, label_files=tuple(label_files), buffer_m=buffer_m,
                        buffer_field=buffer_field, labels_crs=labels_crs, all_touched=all_touched)
    cfg = UpdateConfig(per_class=per_class, short_per_class=short_per_class, long_per_class=long_per_class,
                       add_classes=add_classes,
                       train=TrainConfig(epochs=epochs, optimizer=optimizer, lr=lr, seed=seed, device=device,
                                         patience=max(1, min(2, epochs)), photometric=0.0))
    s = update_model(model, image, labels, opts, output, memory=memory, memory_out=memory_out, config=cfg,
                     count=count, split=split_text, background=background, raster_crs=raster_crs, seed=seed)
    names = s.bundle.class_names
    chips = s.memory.meta.get("architecture") == "context"
    from geonav_cli import units

    unit = "chips" if chips else "patterns"
    rows = []
    for part, label in (("new_labels", "new labels (held out)"), ("memory", "memory (before this update)")):
        for when in ("before", "after"):
            r = s.rates[part][when]
            if r is None:
                rows.append([label, when, 0, *["-"] * len(names), *(["-"] if chips else ["-", "-"])])
            elif chips:  # the context network: pixel recall per class and balanced accuracy
                rows.append([label, when, r["pixels"], *[("-" if r["recall"][n] is None else f"{100 * r['recall'][n]:.1f}%")
                                                         for n in names], f"{100 * r['balanced_accuracy']:.1f}%"])
            else:
                rows.append([label, when, r["patterns"], *[units.percent(r["rate"][n]) for n in names],
                             units.percent(r["combined_rate"]), units.percent(r["balanced_accuracy"])])
    if chips:
        echo_table(["pixels of", "model", "n", *[f"recall {n}" for n in names], "balanced acc."], rows,
                   title="pixel recall before and after the update")
    else:
        echo_table(["patterns of", "model", "n", *[f"rate {n}" for n in names], "combined", "balanced acc."], rows,
                   title="classification rates before and after the update")
    click.echo(f"wrote {output} ({s.patterns['train']} new train {unit} + {s.patterns['memory_drawn']} from memory, "
               f"{s.seconds:.1f} s)")
    if s.memory_path:
        counts = s.memory.counts()
        held = ", ".join(f"{g} {c['short']}+{c['long']}" for g, c in counts.items())
        click.echo(f"memory {s.memory_path}: {len(s.memory)} {unit} (recent+long-term per class: {held})")
    for note in s.notes:
        click.echo(f"note: {note}", err=True)
    if json_file:
        from geonav.pipeline.outputs import write_json
        write_json(json_file, {"model": output, "rates": s.rates, "patterns": s.patterns,
                               "added_classes": list(s.added_classes), "notes": s.notes, "seconds": s.seconds})
