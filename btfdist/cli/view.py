"""Looking at the material: ``btfdist render`` (pictures, turntables) and ``btfdist view`` (the browser viewer)."""

from __future__ import annotations

import json

import click

from .group import main

SHAPES = ("plane", "sphere", "cylinder")


def _angles(text, what: str):
    """``"THETA,PHI"`` (degrees) -> (theta, phi); a click error names the option."""
    try:
        theta, phi = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r} is not THETA,PHI in degrees (e.g. 45,30)", param_hint=what) from None
    if not (0.0 <= theta <= 90.0) or phi != phi or abs(phi) == float("inf"):
        raise click.BadParameter(f"theta {theta:g} must lie in [0, 90] degrees and phi be finite", param_hint=what)
    return theta, phi


def _pair(text, what: str):
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r} is not U,V", param_hint=what) from None
    if not (a > 0 and b > 0):
        raise click.BadParameter(f"repeats must be positive, got {text}", param_hint=what)
    return a, b


def _scene_options(func):
    options = [
        click.option("--light", "light", default="45,30", show_default=True, metavar="THETA,PHI",
                     help="Direction toward the light, degrees (world frame: the plane's normal is theta 0)."),
        click.option("--view", "view", default="0,0", show_default=True, metavar="THETA,PHI",
                     help="Direction toward the camera (orthographic), degrees."),
        click.option("--shape", type=click.Choice(SHAPES), default="sphere", show_default=True),
        click.option("--size", type=click.IntRange(min=8, max=4096), default=512, show_default=True,
                     help="Pixels per side."),
        click.option("--exposure", type=click.FloatRange(min=0.0, min_open=True), default=None,
                     help="Linear scale before sRGB encoding [from the data: 99.5th percentile at 0.9]."),
        click.option("--rank", type=click.IntRange(min=0), default=None,
                     help="Render with the first RANK components [all]."),
    ]
    for option in reversed(options):
        func = option(func)
    return func


@main.command()
@click.argument("compressed", type=click.Path())
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--raw", "raw", type=click.Path(), default=None,
              help="The raw store: OUT then shows both renderings and their difference, with RMSE and max.")
@_scene_options
@click.option("--repeat", default=None, metavar="U,V", help="Texture repeats along u and v [plane 1,1; sphere 2,1; "
              "cylinder 3,1].")
@click.option("--exr", "exr", type=click.Path(dir_okay=False), default=None,
              help="Also write the linear HDR rendering to this OpenEXR file (with --raw: layers raw and diff).")
@click.option("--turntable", type=click.IntRange(min=1), default=None, metavar="N",
              help="N frames with the light (or --orbit view) going once round; OUT is .gif or .mp4.")
@click.option("--orbit", type=click.Choice(["light", "view"]), default="light", show_default=True,
              help="What goes round in a turntable.")
@click.option("--fps", type=click.FloatRange(min=0.1, max=120), default=12.0, show_default=True,
              help="Turntable frames per second.")
@click.option("--mip", type=click.IntRange(min=0), default=0, show_default=True, metavar="LEVEL",
              help="Render mip level LEVEL of the compressed store (texels box-filtered 2^LEVEL x 2^LEVEL: for a "
                   "material seen from afar).")
@click.option("--gpu", is_flag=True, help="Decode with CuPy on the GPU.")
@click.option("--json", "as_json", is_flag=True, help="Print what was written and the numbers as JSON.")
def render(compressed, out, raw, light, view, shape, size, exposure, rank, repeat, exr, turntable, orbit, fps, mip,
           gpu, as_json):
    """Render the compressed (or raw) BTF store COMPRESSED on a shape into OUT (.png; .gif or .mp4 with
    --turntable): a directional light, an orthographic camera, tone-mapped sRGB."""
    import numpy as np

    from ..io.compressed import open_any
    from ..io.stores import open_btf
    from ..model.sampling import sampler_for
    from ..viz import pictures
    from ..viz.render import render as draw, turntable_angles

    light, view = _angles(light, "--light"), _angles(view, "--view")
    repeat = None if repeat is None else _pair(repeat, "--repeat")
    suffixes = {".gif", ".mp4"} if turntable else {".png"}
    if exr and turntable:
        raise click.UsageError("--exr writes one HDR image; it does not go with --turntable")
    inputs = [compressed] + ([raw] if raw else [])
    pictures.check_picture_output(out, suffixes, inputs)            # before any work
    if exr:
        pictures.check_picture_output(exr, {".exr"}, inputs)
    if mip and raw:
        raise click.UsageError("--mip renders a mip level of the compressed store; the raw store has none to compare")
    ds = open_any(compressed)
    if mip:
        if "btf" in ds.data_vars:
            raise click.UsageError("--mip applies to compressed stores (COMPRESSED is a raw store)")
        from ..model.derive import mip as mip_level

        ds = mip_level(ds, mip)
    sampler = sampler_for(ds)
    reference = None
    if raw:
        reference = sampler_for(open_btf(raw))
        if (reference.ny, reference.nx) != (sampler.ny, sampler.nx) or reference.channels != sampler.channels:
            raise click.UsageError(f"--raw {raw} has {reference.ny} x {reference.nx} texels and channels "
                                   f"{reference.channels}, COMPRESSED {sampler.ny} x {sampler.nx} and {sampler.channels}")
    if rank is not None and sampler.rank is not None and rank > sampler.rank:
        raise click.BadParameter(f"{rank} is above the store's {sampler.rank} components", param_hint="--rank")
    xp = np
    if gpu:
        try:
            import cupy as xp
        except ImportError:
            raise click.UsageError("--gpu needs CuPy (pip install 'btfdist[gpu]')") from None
    scene = dict(shape=shape, size=size, repeat=repeat, rank=rank, xp=xp)
    result = {"out": str(out)}
    if turntable:
        angles = turntable_angles(light if orbit == "light" else view, turntable)
        frames, exposure_used = [], exposure
        diff_top = None
        for angle in angles:
            lv = dict(light=angle, view=view) if orbit == "light" else dict(light=light, view=angle)
            image = draw(sampler, **lv, **{**scene}).rgb()
            panels = [image]
            if reference is not None:
                ref = draw(reference, **lv, **{**scene, "rank": None, "xp": np}).rgb()
                panels.append(ref)
                diff = np.sqrt(np.mean((image - ref) ** 2, axis=-1))
                diff_top = diff_top or max(float(diff.max()), 1e-30)
                panels.append(_colormap(diff / diff_top))
            if exposure_used is None:
                exposure_used = pictures.default_exposure(panels[1] if reference is not None else image)
            frames.append(np.concatenate([pictures.pixels(p, exposure_used) if p.dtype != np.uint8 else p
                                          for p in panels], axis=1))
        pictures.write_turntable(out, frames, inputs, fps=fps)
        result.update(frames=len(frames), exposure=exposure_used, orbit=orbit)
    else:
        image = draw(sampler, light=light, view=view, **scene)
        rgb = image.rgb()
        mask = image.mask.get() if hasattr(image.mask, "get") else np.asarray(image.mask)
        if reference is None:
            exposure = exposure or pictures.default_exposure(rgb)
            pictures.write_png(out, pictures.pixels(rgb, exposure), inputs)
            layers = {"": rgb}
        else:
            ref = draw(reference, light=light, view=view, **{**scene, "rank": None, "xp": np}).rgb()
            exposure = exposure or pictures.default_exposure(ref)
            title = (f"{shape}, light ({light[0]:g}, {light[1]:g}), view ({view[0]:g}, {view[1]:g}), "
                     f"{'rank ' + str(rank) if rank is not None else f'k = {sampler.rank}'}")
            stats = pictures.comparison_figure(out, rgb, ref, mask, exposure, title, inputs)
            result.update(stats)
            layers = {"": rgb, "raw": ref, "diff": rgb - ref}
        if exr:
            pictures.write_exr(exr, layers, inputs)
            result["exr"] = str(exr)
        result["exposure"] = exposure
    if as_json:
        click.echo(json.dumps(result, indent=2))
        return
    extra = ""
    if "rmse" in result:
        extra = (f"; against the raw rendering: RMSE {result['rmse']:.4g} ({100 * result['relative_rmse']:.2f} %), "
                 f"max {result['max']:.4g} over {result['pixels']} pixels")
    click.echo(f"wrote {out}" + (f" and {exr}" if exr else "") + f" (exposure {result['exposure']:.4g}){extra}")


def _colormap(x):
    """Values in [0, 1] as magma RGB in [0, 1] (the difference panel of a turntable frame)."""
    import numpy as np
    from matplotlib import colormaps

    return np.asarray(colormaps["magma"](np.clip(x, 0.0, 1.0))[..., :3] * 255.0 + 0.5, dtype=np.uint8)


@main.command()
@click.argument("compressed", type=click.Path())
@click.option("--raw", "raw", type=click.Path(), default=None,
              help="The raw store, rendered by the server beside the live view.")
@click.option("--port", type=click.IntRange(min=0, max=65535), default=8765, show_default=True,
              help="Port on 127.0.0.1 (0: any free port).")
@_scene_options
@click.option("--open", "open_browser", is_flag=True, help="Open the page in the default browser.")
def view(compressed, raw, port, light, view, shape, size, exposure, rank, open_browser):
    """Serve a relighting viewer of COMPRESSED on 127.0.0.1 (WebGL2: decoded on the browser's GPU); Ctrl-C stops."""
    from ..io.compressed import open_compressed
    from ..io.stores import open_btf
    from ..viz.viewer import ViewerData, serve

    defaults = dict(light=list(_angles(light, "--light")), view=list(_angles(view, "--view")), shape=shape,
                    size=size, exposure=exposure, rank=rank)
    data = ViewerData(open_compressed(compressed), open_btf(raw) if raw else None, defaults)
    if rank is not None and rank > data.sampler.rank:
        raise click.BadParameter(f"{rank} is above the store's {data.sampler.rank} components", param_hint="--rank")
    serve(data, port, announce=lambda url: click.echo(f"serving {url} (Ctrl-C stops)", nl=True), open_browser=open_browser)
