"""``lrnav-geo stack``: one multi-band VRT from single-band files (R, G, B, NIR ...)."""
from __future__ import annotations

import click


@click.command(name="stack")
@click.argument("band_files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The VRT to write (.vrt).")
@click.option("--names", default=None, metavar="N1,N2,...",
              help="Band descriptions, one per file (default from the file names: _R red, _G green, _B blue, "
                   "_N nir, else the last part of the name).")
def command(band_files, output, names):
    """Stack BAND_FILES (one band each, one grid) into a VRT that every command reads as one image.

    \b
      lrnav-geo stack WV03_R.tif WV03_G.tif WV03_B.tif WV03_N.tif -o rgbn.vrt
      lrnav-geo dataset rgbn.vrt labels.gpkg ... -o rgbn.npz

    Nothing is copied: the VRT refers to the files by absolute path. Band i of the VRT is band 1 of
    file i, with its description and colour interpretation (red, green, blue, nir) set, so that a
    model records its bands and warns when an image's differ. The same as 'gdalbuildvrt -separate'.
    """
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.stack import stack_band_files

    refuse_overwrite({"output": output}, {"a band file": list(band_files)})
    name_list = None if names is None else [n.strip() for n in names.split(",")]
    res = stack_band_files(band_files, output, names=name_list)
    click.echo(f"wrote {res.path}: {res.width}x{res.height} px, {len(res.band_names)} bands "
               f"({', '.join(res.band_names)}), {res.dtype}")
