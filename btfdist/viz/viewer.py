"""``btfdist view``: a relighting viewer in the browser, served on 127.0.0.1 by tornado.

The page (``static/index.html`` and ``static/viewer.js``, shipped in the package: no CDN, no external
request) draws the material on a plane, a sphere or a cylinder under a directional light that the user drags,
with an orbiting camera, a rank slider (a prefix of the components) and an exposure slider. It decodes in a
WebGL2 fragment shader from the factors as float textures, with the same scene (:mod:`btfdist.viz.render`),
the same interpolation weights (the tables of :meth:`btfdist.model.mesh.DirectionMesh.tables`, the bilinear
texel rule of :func:`btfdist.model.sampling.texel_weights`) and the same tone mapping as ``btfdist render``, so
a screenshot matches ``btfdist render`` at the same light, view and exposure to 8-bit rounding. With a raw
store, the server renders it (:func:`btfdist.viz.render.render`, on the CPU) beside the live view.

Endpoints: ``/`` and ``/viewer.js`` (the page), ``/meta.json`` (sizes, directions, mesh tables, defaults),
``/data/basis.f32`` (``U S`` with the mean as one more component, per basis, row (view, light, channel),
groups of 4 components; little-endian float32), ``/data/coef.f32`` (V per texel with a constant 1 for the
mean, the same groups), ``/data/labels.i32`` (a LocalPCA texel's cluster), and ``/render/raw.png`` and
``/render/compressed.png`` (query ``light=T,P&view=T,P&shape=S&size=N&exposure=X&rank=K``: the library's
renderings).
"""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np

from ..model.compressed import kind_of
from ..model.localpca import LocalPCASampler
from ..model.sampling import PCASampler, TexelRows, sampler_for
from .render import EXTENT, REPEAT, SHAPES, render

__all__ = ["ViewerData", "make_app", "serve"]

#: The page's files, in the package.
STATIC = ("index.html", "viewer.js")


class ViewerData:
    """What the page loads: the factors packed for float textures and the mesh tables.

    Parameters
    ----------
    compressed : xarray.Dataset
        A compressed BTF of any kind.
    raw : xarray.Dataset, optional
        The raw BTF, rendered by the server beside the live view.
    defaults : dict, optional
        Initial ``shape``, ``light``, ``view``, ``size``, ``exposure``, ``rank``.
    """

    def __init__(self, compressed, raw=None, defaults=None):
        self.sampler = sampler_for(compressed)
        if not isinstance(self.sampler, (PCASampler, LocalPCASampler)):
            raise ValueError("the viewer shows compressed stores (pca, per-channel, localpca), not raw ones; give "
                             "the raw store with --raw")
        self.raw = None if raw is None else sampler_for(raw)
        self.kind = kind_of(compressed)
        s = self.sampler
        basis = s._basis_host                                     # (n_basis, rows, C, k + 1), mean last
        n_basis, rows, C, K = basis.shape
        self.groups = math.ceil(K / 4)
        packed = np.zeros((n_basis, rows, C, self.groups * 4), dtype=np.float32)
        packed[..., :K] = basis
        self.basis = packed
        if isinstance(s, PCASampler):
            V = np.asarray(s.rows(np).load()._full, dtype=np.float32)   # (n, k)
            labels = np.zeros(V.shape[0], dtype=np.int32)
        else:
            V = np.asarray(TexelRows(s._W, np, np.float32).load()._full)
            labels = np.asarray(TexelRows(s._labels, np).load()._full, dtype=np.int32)
        coef = np.zeros((V.shape[0], self.groups * 4), dtype=np.float32)
        coef[:, :K - 1] = V
        coef[:, K - 1] = 1.0
        self.coef = coef
        self.labels = labels
        d = {"shape": "sphere", "light": [45.0, 30.0], "view": [0.0, 0.0], "size": 512, "exposure": None,
             "rank": s.rank}
        d.update({key: value for key, value in (defaults or {}).items() if value is not None})
        if d["exposure"] is None:   # the library's choice for the initial rendering
            from .pictures import default_exposure

            first = render(self.raw or s, shape=d["shape"], size=min(int(d["size"]), 256), light=d["light"],
                           view=d["view"])
            d["exposure"] = default_exposure(first.rgb())
        self.defaults = d

    def meta(self) -> dict:
        """The page's description of the store and the scene.

        Returns
        -------
        dict
        """
        s = self.sampler
        return {
            "kind": self.kind, "ny": s.ny, "nx": s.nx, "rank": s.rank, "components": s.rank + 1,
            "groups": self.groups, "channels": s.channels, "n_view": s.n_view, "n_light": s.n_light,
            "n_basis": int(self.basis.shape[0]), "rows": int(self.basis.shape[1]),
            "local": self.kind == "localpca", "cosine_in_data": bool(s.cosine_in_data),
            "view_mesh": s.view_mesh.tables(), "light_mesh": s.light_mesh.tables(),
            "shapes": list(SHAPES), "repeat": {k: list(v) for k, v in REPEAT.items()},
            "extent": EXTENT, "has_raw": self.raw is not None, "defaults": self.defaults,
        }

    def render_png(self, which: str, args: dict) -> bytes:
        """A library rendering as PNG bytes (``which`` = "raw" or "compressed").

        Parameters
        ----------
        which : {"raw", "compressed"}
        args : dict of str to str
            The query: ``light``, ``view``, ``shape``, ``size``, ``exposure``, ``rank``.

        Returns
        -------
        bytes
        """
        import io

        import imageio.v3 as iio

        from .pictures import pixels

        source = self.raw if which == "raw" else self.sampler
        if source is None:
            raise KeyError("no raw store was given (btfdist view ... --raw RAW)")
        d = self.defaults

        def pair(text, default):
            if text is None:
                return tuple(default)
            a, b = (float(v) for v in text.split(","))
            return a, b

        shape = args.get("shape", d["shape"])
        size = min(int(args.get("size", d["size"])), 1024)
        rank = None if which == "raw" else int(args.get("rank", d["rank"]))
        image = render(source, shape=shape, size=size, light=pair(args.get("light"), d["light"]),
                       view=pair(args.get("view"), d["view"]), rank=rank)
        buf = io.BytesIO()
        iio.imwrite(buf, pixels(image.rgb(), float(args.get("exposure", d["exposure"]))), extension=".png")
        return buf.getvalue()


def make_app(data: ViewerData):
    """The tornado application serving ``data``.

    Parameters
    ----------
    data : ViewerData

    Returns
    -------
    tornado.web.Application
    """
    import tornado.web

    static = resources.files("btfdist.viz") / "static"
    blobs = {"basis.f32": data.basis.astype("<f4").tobytes(), "coef.f32": data.coef.astype("<f4").tobytes(),
             "labels.i32": data.labels.astype("<i4").tobytes()}
    types = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8"}

    class Page(tornado.web.RequestHandler):
        def get(self, name=""):
            name = name or "index.html"
            if name not in STATIC:
                raise tornado.web.HTTPError(404)
            self.set_header("Content-Type", types["." + name.rsplit(".", 1)[1]])
            self.set_header("Cache-Control", "no-store")
            self.write((static / name).read_bytes())

    class Meta(tornado.web.RequestHandler):
        def get(self):
            self.set_header("Content-Type", "application/json")
            self.write(json.dumps(data.meta()))

    class Blob(tornado.web.RequestHandler):
        def get(self, name):
            if name not in blobs:
                raise tornado.web.HTTPError(404)
            self.set_header("Content-Type", "application/octet-stream")
            self.write(blobs[name])

    class Render(tornado.web.RequestHandler):
        def get(self, which):
            args = {key: self.get_argument(key) for key in self.request.arguments}
            try:
                png = data.render_png(which, args)
            except (KeyError, ValueError) as err:
                raise tornado.web.HTTPError(400, reason=" ".join(str(err).split())[:200]) from None
            self.set_header("Content-Type", "image/png")
            self.write(png)

    class NoIcon(tornado.web.RequestHandler):
        def get(self):
            self.set_status(204)

    return tornado.web.Application([
        (r"/favicon\.ico", NoIcon), (r"/", Page), (r"/(index\.html|viewer\.js)", Page), (r"/meta\.json", Meta),
        (r"/data/([a-z0-9.]+)", Blob), (r"/render/(raw|compressed)\.png", Render),
    ])


def serve(data: ViewerData, port: int = 8765, *, announce=print, open_browser: bool = False) -> None:
    """Serve the viewer on 127.0.0.1 until interrupted.

    Parameters
    ----------
    data : ViewerData
    port : int
        0 picks a free port.
    announce : callable
        Called with the page's URL once the server listens.
    open_browser : bool
        Open the page in the default browser.
    """
    import socket

    import tornado.ioloop
    import tornado.netutil

    sockets = tornado.netutil.bind_sockets(int(port), address="127.0.0.1", family=socket.AF_INET)
    server = make_app(data)
    import tornado.httpserver

    http = tornado.httpserver.HTTPServer(server, max_body_size=1 << 20)
    http.add_sockets(sockets)
    url = f"http://127.0.0.1:{sockets[0].getsockname()[1]}/"
    announce(url)
    if open_browser:
        import webbrowser

        webbrowser.open(url)
    try:
        tornado.ioloop.IOLoop.current().start()
    finally:
        http.stop()
