"""Per-channel compressed BTFs in the data model: the joint view of a per-channel model."""

import numpy as np
import xarray as xr

from _reference import tol


def test_as_joint_equals_the_per_channel_model(rng):
    from btfdist.model.decode import decode
    from btfdist.model.percolor import COLOR_MODELS, as_joint

    names, forward = COLOR_MODELS["ycbcr"]
    nv, nl, ny, nx, ks = 3, 4, 5, 6, (4, 2, 1)
    comp = xr.Dataset(attrs={"compressed_kind": "per-channel", "color_model": "ycbcr", "color_channels": list(names),
                             "to_rgb": np.linalg.inv(forward).tolist()})
    channels = []
    for name, kc in zip(names, ks):
        U, S, V, mean = (rng.standard_normal((nv, nl, kc)), rng.uniform(1, 2, kc), rng.standard_normal((ny, nx, kc)),
                         rng.standard_normal((nv, nl)))
        comp[f"U_{name}"] = (("view", "light", f"component_{name}"), U)
        comp[f"S_{name}"] = ((f"component_{name}",), S)
        comp[f"V_{name}"] = (("y", "x", f"component_{name}"), V)
        comp[f"mean_{name}"] = (("view", "light"), mean)
        channels.append(mean[..., None, None] + np.einsum("vlk,k,yxk->vlyx", U, S, V))
    expected = np.einsum("rc,cvlyx->vlryx", np.linalg.inv(forward), np.stack(channels))
    joint = as_joint(comp)
    got = joint["mean"].values[..., None, None] + np.einsum("vlck,k,yxk->vlcyx", joint.U.values, joint.S.values,
                                                           joint.V.values)
    assert np.max(np.abs(got - expected)) <= tol(np.float64, 64) * np.max(np.abs(expected))
    assert np.max(np.abs(decode(comp).values - expected)) <= tol(np.float32, 8) * np.max(np.abs(expected))
