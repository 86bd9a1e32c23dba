"""``lrnav-geo rasterize``: burn vector labels into per-class masks on an image's grid."""
from __future__ import annotations

import click

from geonav_cli.options import class_options, echo_table, format_resolution, progress, raster_options


@click.command(name="rasterize")
@click.argument("image", type=click.Path(dir_okay=False))
@click.argument("labels", required=False, type=click.Path(dir_okay=False))
@class_options
@raster_options
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Mask GeoTIFF to write: one uint8 band per class, last band 'labelled'.")
@click.option("--quicklook", type=click.Path(dir_okay=False), default=None,
              help="The PNG of the image with the masks coloured (default: OUTPUT with .png).")
@click.option("--no-quicklook", is_flag=True, help="Do not write the quicklook PNG.")
def command(image, labels, labels_crs, class_field, classes, label_files, buffer_m, buffer_field,
            all_touched, bands, raster_crs, output, quicklook, no_quicklook):
    """Burn vector LABELS into class masks on the grid of IMAGE.

    Classes come either from one LABELS file with an attribute field, or from one file per class
    (LABELS omitted):

    \b
      lrnav-geo rasterize image.tif labels.gpkg --class-field Cinqclasses \\
          --classes 1=forest,2=water,3=road,4=building -o masks.tif
      lrnav-geo rasterize image.tif --label building=buildings.gpkg \\
          --label road=roads.shp --buffer-m 6 -o masks.tif

    The output has the image's exact grid, one band per class in the order given (band description =
    class name, 1 = present), a last band 'labelled', and 255 where the image has no data. A PNG
    quicklook (the image with the masks coloured) is written beside it unless --no-quicklook.
    """
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.rasterize import rasterize_labels

    if no_quicklook:
        quicklook = None
    elif quicklook is None:  # written by default, as every command's quicklook (docs/vocabulary.md)
        import os
        quicklook = os.path.splitext(output)[0] + ".png"
    refuse_overwrite({"output": output, "quicklook": quicklook},
                     {"the input image": image, "the labels": [labels, *(_label_file(x) for x in label_files)]})

    with progress("burning labels", unit="block") as cb:
        summary = rasterize_labels(image, output, labels_path=labels, class_field=class_field, classes=classes,
                                   label_files=label_files, buffer_m=buffer_m, buffer_field=buffer_field,
                                   labels_crs=labels_crs, all_touched=all_touched, bands=bands,
                                   crs=raster_crs, quicklook_path=quicklook, progress=cb)
    g = summary.grid
    epsg = g.crs.to_epsg()
    click.echo(f"wrote {summary.out_path}: {g.width}x{g.height} px, {format_resolution(g)}, "
               f"{'EPSG:%d' % epsg if epsg else g.crs.name}, bands {', '.join(summary.class_names)}, labelled")
    echo_table(["class", "polygons", "pixels", "fraction"], summary.table_rows(),
               title=f"pixel fractions of {summary.valid_pixels} valid pixels"
                     + (" (all touched)" if all_touched else " (pixel centres)"))
    if summary.quicklook_path:
        click.echo(f"quicklook: {summary.quicklook_path}")


def _label_file(item: str) -> str | None:
    """The FILE of a ``--label NAME=FILE`` item (``None`` if malformed: the library refuses it)."""
    name, sep, path = item.partition("=")
    return path if sep else None
