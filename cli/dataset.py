"""``lrnav-geo dataset``: build a training set with spatially disjoint splits: dense chips (the context
network's) or Method A / Method B patches (the reference network's)."""
from __future__ import annotations

import os

import click

from geonav_cli.options import as_options, class_options, echo_table, progress, raster_options


@click.command(name="dataset")
@click.argument("image", required=False, type=click.Path())
@click.argument("labels", required=False, type=click.Path(dir_okay=False))
@class_options
@raster_options
@click.option("--masks", "masks_file", default=None, type=click.Path(dir_okay=False),
              help="A masks GeoTIFF from 'lrnav-geo rasterize' for IMAGE, instead of vector LABELS.")
@click.option("--extra-image", "more_images", multiple=True, type=click.Path(dir_okay=False), metavar="IMAGE2",
              help="Another image labelled by the same LABELS / --label files, e.g. another tile under the same "
                   "building layer (repeatable).")
@click.option("--image", "old_images", multiple=True, type=click.Path(dir_okay=False), hidden=True,
              help="Deprecated spelling of --extra-image.")
@click.option("--pair", "pairs", multiple=True, nargs=2, type=click.Path(dir_okay=False), metavar="IMAGE2 LABELS2",
              help="Another image with its own labels: a vector file or a masks GeoTIFF (repeatable).")
@click.option("--list", "list_file", default=None, type=click.Path(dir_okay=False),
              help="A text file of image/label pairs, one per line: IMAGE LABELS [AREA] (paths relative to the "
                   "list's folder; '#' starts a comment). Adds to IMAGE LABELS if those are given.")
@click.option("--area", "areas", multiple=True, metavar="NAME",
              help="The area of each image, in the order IMAGE, --extra-image ..., --pair ... (repeatable; default: the "
                   "image's file name). Chips sets balance training over areas and can be split by area.")
@click.option("--method", type=click.Choice(["auto", "chips", "A", "B", "a", "b"]), default="auto", show_default=True,
              help="chips: S x S chips with a label on every pixel (dense labels, the context network); "
                   "A: presence of each class in the patch; B: class of the centre pixel (patches, the reference "
                   "network). auto: chips, or A when OUTPUT ends with .npz (a patch set, as before chips existed).")
@click.option("--count", type=int, default=None,
              help="Patches in all splits together (default 30000); chips: the most chips to keep (default: all).")
@click.option("--chip-px", type=int, default=256, show_default=True,
              help="Chips: chip side in pixels at the set's GSD (a multiple of 16).")
@click.option("--validation-share", type=float, default=0.15, show_default=True,
              help="Chips: share of each area's training chips held out for early stopping.")
@click.option("--split", "split_text", default="halves", show_default=True,
              help="halves (top/bottom), halves:lr, blocks:B (B x B px checkerboard), images or areas (whole "
                   "images / whole areas per split).")
@click.option("--test-share", type=float, default=0.3, show_default=True,
              help="Share of blocks/images for testing (halves: always the second half).")
@click.option("--calibration-share", type=float, default=0.15, show_default=True,
              help="Share of the non-test part held out for calibration.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every random choice.")
@click.option("--patch-px", type=int, default=29, show_default=True, help="Patch edge P in pixels (odd, >= 5).")
@click.option("--min-pixels", type=int, default=100, show_default=True,
              help="Method A: pixels a class must cover to be present (1..min-1 = ambiguous, discarded).")
@click.option("--unlabelled", default="absent", show_default=True, metavar="absent|discard:X",
              help="Method A: unlabelled pixels mean absence of every class, or discard patches with more than X % unlabelled.")
@click.option("--background", default=None, metavar="NAME",
              help="Method B: keep centres no label covers as a class NAME (e.g. other) instead of discarding them.")
@click.option("--balance", type=float, default=None, metavar="SHARE",
              help="Method A: each class present on at least SHARE of the patches (e.g. 0.2), where possible.")
@click.option("--max-nodata", type=float, default=0.0, show_default=True,
              help="Largest share of nodata pixels tolerated in a patch.")
@click.option("--gsd", "gsd_m", type=float, default=None, metavar="M",
              help="Resample every image to M ground metres per pixel first (GDAL: average when coarsening, "
                   "bilinear when refining); a model trained on the set then resamples images to M m too. Chips: "
                   "default the median GSD of the images (images more than 4x apart need --gsd).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Training set to write (.npz for patches; chips: a safetensors file, e.g. chips.lrchips).")
@click.option("--quicklook", default=None, type=click.Path(dir_okay=False),
              help="PNG of splits and sampled centres (default: OUTPUT with .png).")
@click.option("--no-quicklook", is_flag=True, help="Do not write the quicklook PNG.")
def command(image, labels, labels_crs, class_field, classes, label_files, buffer_m, buffer_field, all_touched,
            bands, raster_crs, masks_file, more_images, old_images, pairs, list_file, areas, method, count, chip_px,
            validation_share, split_text, test_share, calibration_share, seed, patch_px, min_pixels, unlabelled,
            background, balance, max_nodata, gsd_m, output, quicklook, no_quicklook):
    """Cut a training set from IMAGE and its LABELS: dense chips, or P x P patches.

    Chips for the context network, every labelled pixel a sample (LABELS may be vector polygons, a masks
    GeoTIFF from 'lrnav-geo rasterize' or a label raster with a value map such as --classes 255=building):

    \b
      lrnav-geo dataset 22978945_15.tif buildings_22978945_15.gpkg --class-field class \\
        --classes 1=building --method chips --background other -o chips.lrchips

    Many images and areas: --pair IMAGE2 LABELS2 (repeatable), --list pairs.txt, IMAGE as a folder of
    images with their labels beside them (NAME.tif + NAME.gpkg / NAME_buildings.gpkg / NAME_mask.tif),
    --area NAME per image, --split areas.

    Method A (presence, tolerant of sloppy labels):

    \b
      lrnav-geo dataset 22978945_15.tif buildings_22978945_15.gpkg --class-field class \\
        --classes 1=building --method A --split halves -o train_a.npz

    Method B (centre pixel, pixel-precise maps), with unlabelled centres as a class:

    \b
      lrnav-geo dataset 22978945_15.tif buildings_22978945_15.gpkg --class-field class \\
        --classes 1=building --method B --background other -o train_b.npz

    Several images: --extra-image IMAGE2 (same labels) or --pair IMAGE2 LABELS2 (own labels). LABELS may
    be a masks GeoTIFF from 'lrnav-geo rasterize' (or use --masks). Train, test and calibration
    patches never share a pixel.
    """
    from geonav.pipeline.dataset import SplitSpec
    from geonav.errors import InputError
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, make_dataset, pairs_from_folder, \
        pairs_from_list

    from geonav_cli.options import renamed
    more_images = renamed(more_images, old_images, "--image", "--extra-image", unset=(),
                          why="an image more, with the same labels; update's and route's --image is the image")
    listed = pairs_from_list(list_file) if list_file else []
    if image is None and not listed:
        raise InputError("no image given: pass IMAGE LABELS, a folder of images and labels, or --list pairs.txt")
    if image is not None and os.path.isdir(image):
        if labels is not None:
            raise InputError(f"{image} is a folder: its labels are found beside each image; drop LABELS ({labels})")
        listed = pairs_from_folder(image) + listed
        image = None
    if image is None:
        all_pairs = listed
        if more_images:
            raise InputError("--extra-image shares the labels of IMAGE: give IMAGE LABELS, or use --pair")
        all_pairs = all_pairs + [ImagePair(i, l) for i, l in pairs]
        return _build(all_pairs, areas, list_file, method, count, chip_px, validation_share, split_text, test_share,
                      calibration_share, seed, patch_px, min_pixels, unlabelled, background, balance, max_nodata,
                      bands, raster_crs, gsd_m, output, quicklook, no_quicklook, class_field, classes, label_files,
                      buffer_m, buffer_field, labels_crs, all_touched)
    if masks_file is not None:
        if labels is not None:
            raise InputError(f"give either LABELS ({labels}) or --masks ({masks_file}), not both")
        labels = masks_file
    if labels is None and not label_files:
        raise InputError(f"no labels for {image}: pass LABELS (vector file or masks GeoTIFF), --masks or --label NAME=FILE")
    if more_images and labels is not None and labels.lower().endswith((".tif", ".tiff", ".vrt")):
        raise InputError(f"--extra-image shares the labels of {image}, but {labels} is a masks GeoTIFF of that image's grid; "
                         "use --pair IMAGE2 MASKS2 instead")
    all_pairs = [ImagePair(image, labels)] + [ImagePair(i, labels) for i in more_images] + [ImagePair(i, l) for i, l in pairs]
    all_pairs += listed
    return _build(all_pairs, areas, list_file, method, count, chip_px, validation_share, split_text, test_share,
                  calibration_share, seed, patch_px, min_pixels, unlabelled, background, balance, max_nodata, bands,
                  raster_crs, gsd_m, output, quicklook, no_quicklook, class_field, classes, label_files, buffer_m,
                  buffer_field, labels_crs, all_touched)


def _build(all_pairs, areas, list_file, method, count, chip_px, validation_share, split_text, test_share,
           calibration_share, seed, patch_px, min_pixels, unlabelled, background, balance, max_nodata, bands,
           raster_crs, gsd_m, output, quicklook, no_quicklook, class_field, classes, label_files, buffer_m,
           buffer_field, labels_crs, all_touched):
    from dataclasses import replace
    from geonav.errors import InputError
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, SplitSpec, make_dataset
    if areas:
        if len(areas) != len(all_pairs):
            raise InputError(f"--area was given {len(areas)} time(s) for {len(all_pairs)} image(s); give one --area "
                             f"per image, in the order IMAGE, --extra-image ..., --pair ... (or areas in the --list file)")
        all_pairs = [replace(p, area=a) for p, a in zip(all_pairs, areas)]
    image = all_pairs[0].image
    more_images = [p.image for p in all_pairs[1:]]
    opts = ClassOptions(class_field=class_field, classes=classes, label_files=tuple(label_files), buffer_m=buffer_m,
                        buffer_field=buffer_field, labels_crs=labels_crs, all_touched=all_touched)
    split = SplitSpec.parse(split_text, test_share=test_share, calibration_share=calibration_share)
    if method == "auto":
        method = "A" if str(output).lower().endswith(".npz") else "chips"
    if no_quicklook:
        quicklook = None
    elif quicklook is None:
        quicklook = os.path.splitext(output)[0] + ".png"
    from geonav.pipeline.outputs import refuse_overwrite
    label_paths = [p.labels for p in all_pairs] + [i.partition("=")[2] or None for i in label_files]
    refuse_overwrite({"output": output, "quicklook": quicklook},
                     {"an input image": [p.image for p in all_pairs], "the labels": label_paths,
                      "the list of pairs": list_file})
    if split_text.strip().lower() == "images":
        images = [p.image for p in all_pairs]
        for j, a in enumerate(images):
            for b in images[:j]:
                if os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b):
                    raise InputError(f"--split images: {a} is given twice (also as {b}); train and test would be "
                                     "the same pixels; give different images or use --split halves/blocks:256")
    if method.lower() == "chips":
        from geonav.pipeline.chips import ChipsConfig, make_chips
        ccfg = ChipsConfig(chip_px=chip_px, count=count, split=split, validation_share=validation_share, seed=seed,
                           background=background, gsd_m=gsd_m, bands=bands, raster_crs=raster_crs)
        with progress("reading and cutting chips", unit="step") as cb:
            build = make_chips(all_pairs, opts, ccfg, output, quicklook=quicklook, progress=cb)
        return _report_chips(build, output, quicklook)
    cfg = DatasetConfig(method=method, count=30000 if count is None else count, split=split,
                        seed=seed, patch_px=patch_px, min_pixels=min_pixels, unlabelled=unlabelled,
                        background=background, balance=balance, max_nodata=max_nodata, bands=bands,
                        raster_crs=raster_crs, gsd_m=gsd_m)
    with progress("reading and sampling", unit="step") as cb:
        build = make_dataset(all_pairs, opts, cfg, output, quicklook=quicklook, progress=cb)
    _report(build, output, quicklook)


def _report_chips(build, output: str, quicklook: str | None) -> None:
    m = build.meta
    names = m["class_names"]
    chips = m["counts"]["chips"]
    per = m["counts"]["pixels_per_split_class"]
    click.echo(f"wrote {output}: {sum(chips.values())} chips of {m['chip_px']}x{m['chip_px']} px at "
               f"{m['gsd_m']:.3g} m, {len(m['bands'])} band(s), {len(m['images'])} image(s), {len(m['areas'])} area(s)")
    rows = []
    for s in ("train", "validation", "test", "calibration"):
        tot = sum(per[s])
        rows.append([s, chips[s], tot, *[f"{v / tot:.1%}" if tot else "-" for v in per[s]]])
    echo_table(["split", "chips", "labelled px", *names], rows, title="chips per split (per class: share of labelled pixels)")
    rows = [[a["name"], len(a["images"]), *a["pixels_per_class"]] for a in m["areas"]]
    echo_table(["area", "images", *[f"{n} px" for n in names]], rows, title="areas")
    for note in build.notes:
        click.echo(f"warning: {as_options(note)}", err=True)
    if quicklook:
        click.echo(f"quicklook: {quicklook}")


def _report(build, output: str, quicklook: str | None) -> None:
    from geonav.pipeline.dataset import SPLIT_NAMES

    ts = build.training_set
    counts = ts.meta["counts"]
    names = ts.class_names
    click.echo(f"wrote {output}: {len(ts)} patches of {ts.patch_px}x{ts.patch_px} px, {ts.patches.shape[1]} band(s), "
               f"Method {ts.method}, {len(ts.meta['images'])} image(s)")
    what = "present" if ts.method == "A" else "centre class"
    rows = []
    for s in SPLIT_NAMES:
        n = counts["sampled"][s]
        cells = [f"{v} ({v / n:.0%})" if n else "0" for v in (counts["per_class"][s][k] for k in names)]
        rows.append([s, n, counts["possible"][s], *cells])
    echo_table(["split", "patches", "possible", *names], rows, title=f"patches per split (per class: {what})")
    cand = max(1, counts["candidates"])
    rows = [[reason, n, f"{n / cand:.1%}"] for reason, n in counts["discarded"].items()]
    total = sum(counts["discarded"].values())
    rows.append(["all reasons", total, f"{total / cand:.1%}"])
    rows.append(["eligible (kept)", counts["eligible"], f"{counts['eligible'] / cand:.1%}"])
    echo_table(["discarded because", "candidates", "share"], rows,
               title=f"{counts['candidates']} candidate patches (every centre whose patch lies inside an image)")
    for note in counts["notes"]:
        click.echo(f"warning: {as_options(note)}", err=True)
    if quicklook:
        click.echo(f"quicklook: {quicklook}")
