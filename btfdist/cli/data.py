"""The data commands: synth, show, decode, import-images, export-dfmf, import-dfmf."""

from __future__ import annotations

import click

from .group import main


@main.command()
@click.argument("out", type=click.Path(dir_okay=True, file_okay=False))
# The choices repeat btfdist.synth.materials.MATERIALS (a test keeps them equal) so that --help need not import
# scikit-image.
@click.option("--material", type=click.Choice(["brick", "grass", "gravel", "lambert", "mosaic"]), default="brick",
              show_default=True, help="Surface: a texture photograph shipped by scikit-image, or a test material.")
@click.option("--size", type=click.IntRange(min=1), default=64, show_default=True, help="Texels along y and x.")
@click.option("--sampling", type=click.Choice(["ubo2003", "ubo2014"]), default="ubo2003", show_default=True,
              help="View and light direction set (81 or 151 directions).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seeds the colour palette, the window into the photograph and the noise.")
@click.option("--noise", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="Relative standard deviation of multiplicative sensor noise.")
@click.option("--shadows/--no-shadows", default=True, show_default=True, help="Mesoscale self-shadowing.")
@click.option("--masking/--no-masking", default=True, show_default=True, help="Mesoscale masking.")
@click.option("--parallax/--no-parallax", default=True, show_default=True, help="Parallax offset of the lookup.")
@click.option("--float16", "half", is_flag=True, help="Store float16 on disk (default float32).")
@click.option("--compressor", type=click.Choice(["none", "zstd"]), default="none", show_default=True,
              help="Chunk compression on disk.")
@click.option("--lowrank", "rank", type=click.IntRange(min=1), default=None, metavar="RANK",
              help="Instead of rendering: low-rank (RANK) plus --noise Gaussian noise, made on the GPU where "
                   "there is one and written by many threads (benchmark stores of tens of GB).")
@click.option("--directions", type=click.IntRange(min=1), default=95, show_default=True,
              help="With --lowrank: views and lights each (spiral directions).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT.")
def synth(out, material, size, sampling, seed, noise, shadows, masking, parallax, half, compressor, rank,
          directions, overwrite):
    """Write a synthetic BTF to the Zarr store OUT (rendered chunk by chunk, flat memory)."""
    dtype = "float16" if half else None
    if rank is not None:
        from ..synth.lowrank import write_lowrank

        path = write_lowrank(out, size=size, directions=directions, rank=rank, noise=noise, seed=seed,
                             dtype=dtype or "float32", compressor=compressor, overwrite=overwrite)
    else:
        from ..synth.materials import write_synthetic

        path = write_synthetic(out, material, size, sampling, seed, noise=noise, shadows=shadows, masking=masking,
                               parallax=parallax, dtype=dtype, compressor=compressor, overwrite=overwrite)
    click.echo(f"wrote {path}")


@main.command()
@click.argument("raw", type=click.Path())
@click.argument("out_png", type=click.Path(dir_okay=False))
@click.option("--max-texels", type=click.IntRange(min=8), default=256, show_default=True,
              help="Decimate images to at most this many texels per side.")
@click.option("--exposure", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Linear scale before sRGB encoding (default: from the data).")
def show(raw, out_png, max_texels, exposure):
    """Write a contact sheet of the raw BTF store RAW (view/light pairs and direction sets) to OUT_PNG."""
    from ..viz.show import contact_sheet

    path = contact_sheet(raw, out_png, max_texels=max_texels, exposure=exposure)
    click.echo(f"wrote {path}")


def _range(text):
    """``"5"`` -> 5, ``"2:10"`` -> slice(2, 10), None -> None."""
    if text is None:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return slice(int(a) if a else None, int(b) if b else None)
        return int(text)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not an index or a range A:B") from None


@main.command()
@click.argument("compressed", type=click.Path())
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--view", "view", default=None, help="View index or range A:B [all].")
@click.option("--light", "light", default=None, help="Light index or range A:B [all].")
@click.option("--view-dir", type=(float, float), default=None, metavar="THETA PHI",
              help="The view nearest to this direction (degrees), instead of --view.")
@click.option("--light-dir", type=(float, float), default=None, metavar="THETA PHI",
              help="The light nearest to this direction (degrees), instead of --light.")
@click.option("--y", "y", default=None, help="Texel rows, index or range A:B [all].")
@click.option("--x", "x", default=None, help="Texel columns, index or range A:B [all].")
@click.option("--exposure", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="PNG only: linear scale before sRGB encoding [from the data].")
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT.")
def decode(compressed, out, view, light, view_dir, light_dir, y, x, exposure, overwrite):
    """Decode part of the compressed BTF COMPRESSED into OUT (.png for one view/light pair, or .npy)."""
    from ..io.compressed import open_compressed
    from ..viz.decoded import check_decoded_output, write_decoded
    from ..model.decode import decode as run, nearest_direction

    if view is not None and view_dir is not None or light is not None and light_dir is not None:
        raise click.UsageError("give an index or a direction for view and light, not both")
    ds = open_compressed(compressed)
    check_decoded_output(out, [compressed], overwrite=overwrite)  # before decoding
    v = nearest_direction(ds, "view", *view_dir) if view_dir else _range(view)
    l_ = nearest_direction(ds, "light", *light_dir) if light_dir else _range(light)
    decoded = run(ds, view=v, light=l_, y=_range(y), x=_range(x))
    path = write_decoded(decoded, out, exposure=exposure, overwrite=overwrite)
    click.echo(f"wrote {path} ({' x '.join(str(n) for n in decoded.shape)} values)")


@main.command("import-images")
@click.argument("src", type=click.Path())
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--layout", type=click.Choice(["auto", "ubo2003", "utia"]), default="auto", show_default=True,
              help="File naming: UBO2003 tl{t}_pl{p}_tv{t}_pv{p}.* or UTIA tv{t}_pv{p}/tl..._pv{p}.*.")
@click.option("--transfer", type=click.Choice(["auto", "srgb", "linear"]), default="auto", show_default=True,
              help="8-bit images are sRGB by default; float images are linear.")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT.")
def import_images(src, out, layout, transfer, overwrite):
    """Import a measured BTF stored as images (a folder or zip SRC) into the raw Zarr store OUT."""
    from ..io.images import import_images as run

    click.echo(f"wrote {run(src, out, layout=layout, transfer=transfer, overwrite=overwrite)}")


@main.command("export-dfmf")
@click.argument("compressed", type=click.Path())
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--scalar", type=click.Choice(["float16", "float32"]), default="float32", show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing file at OUT.")
def export_dfmf(compressed, out, scalar, overwrite):
    """Write the compressed BTF COMPRESSED as a Bonn DFMF file OUT (readable by btflib and pysmtb)."""
    from ..io.compressed import open_compressed
    from ..io.dfmf import export_dfmf as run

    click.echo(f"wrote {run(open_compressed(compressed), out, scalar=scalar, overwrite=overwrite)}")


@main.command("import-dfmf")
@click.argument("src", type=click.Path(dir_okay=False))
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--orthonormalize", is_flag=True, help="Re-factor so U and V are orthonormal in float64.")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT.")
def import_dfmf(src, out, orthonormalize, overwrite):
    """Read the Bonn DFMF file SRC into a compressed-BTF Zarr store OUT."""
    from ..io.compressed import write_compressed
    from ..io.dfmf import import_dfmf as run
    from ..io.output import check_output

    check_output(out, [src], overwrite=overwrite)  # before reading SRC
    click.echo(f"wrote {write_compressed(run(src, orthonormalize=orthonormalize), out, overwrite=overwrite)}")
