"""Bonn DFMF export and import: byte layout, round trips, agreement with pysmtb's reader, bad files."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from _reference import orthonormality_error, random_orthonormal, tol

from btfdist.io import dfmf
from btfdist.io.dfmf import LOG_TRANSFORM, export_dfmf, import_dfmf
from btfdist.errors import DFMFError

N_VIEW, N_LIGHT, N_CHANNEL, NY, NX, K = 6, 5, 3, 6, 8, 4  # texels not square: catches a width/height swap
M, N = N_VIEW * N_LIGHT * N_CHANNEL, NY * NX
SCALARS = ["float16", "float32"]


def make_compressed(rng, *, dtype=np.float32, spectrum=(8.0, 4.0, 2.0, 1.0), mean_scale=1.0, attrs=None):
    """A compressed BTF from a known factorization: orthonormal U, centred orthonormal V, given S and mean."""
    U = random_orthonormal(rng, M, K)
    V = random_orthonormal(rng, N, K, centred=True)
    mean = mean_scale * (0.5 + rng.random(M))
    return xr.Dataset(
        {
            "U": (("view", "light", "channel", "component"), U.reshape(N_VIEW, N_LIGHT, N_CHANNEL, K).astype(dtype)),
            "S": (("component",), np.asarray(spectrum, dtype=dtype)),
            "V": (("y", "x", "component"), V.reshape(NY, NX, K).astype(dtype)),
            "mean": (("view", "light", "channel"), mean.reshape(N_VIEW, N_LIGHT, N_CHANNEL).astype(dtype)),
        },
        coords={
            "view_theta": ("view", [0.0, 15.0, 15.0, 30.0, 45.0, 75.0]),
            "view_phi": ("view", [0.0, 0.0, 60.0, 120.0, 200.0, 345.0]),
            "light_theta": ("light", [0.0, 11.0, 23.5, 60.0, 67.5]),
            "light_phi": ("light", [0.0, 15.0, -172.5, 90.0, 7.5]),
            "channel": ("channel", ["R", "G", "B"]),
            "y": ("y", np.arange(NY)),
            "x": ("x", np.arange(NX)),
        },
        attrs=dict(attrs or {}),
    )


def factors(ds):
    """(U m x k, S, V n x k, mean m) in float64, in btfdist's matrix convention."""
    U = ds["U"].transpose("view", "light", "channel", "component").values.astype(np.float64)
    V = ds["V"].transpose("y", "x", "component").values.astype(np.float64)
    k = U.shape[-1]
    mean = ds["mean"].transpose("view", "light", "channel").values.astype(np.float64)
    return U.reshape(-1, k), ds["S"].values.astype(np.float64), V.reshape(-1, k), mean.reshape(-1)


def reconstruct(ds):
    U, S, V, mean = factors(ds)
    return (U * S) @ V.T + mean[:, None]


def rounding_bound(ds, scalar):
    """Elementwise bound on |decoded file - reconstruction of ds| for factors stored as ``scalar``.

    The file holds fl(U), fl(S V) and fl(mean) (the products of float32 values are exact in float64, so one
    rounding each). Rounding to nearest errs by at most eps/2 relatively, or by half the smallest subnormal
    below the normal range, so each product u * sv errs by at most (eps + eps^2 / 4) |u| |sv| plus terms in
    the subnormal step t; the sum over components is taken in float64, whose error is far below these.
    """
    U, S, V, mean = factors(ds)
    finfo = np.finfo(np.dtype(scalar))
    t = float(finfo.smallest_subnormal) / 2
    sv = np.abs(V) * S
    relative = tol(scalar, 1.01) * (np.abs(U) @ sv.T + np.abs(mean)[:, None] / 2)
    subnormal = 2 * t * (np.abs(U).sum(1)[:, None] + sv.sum(1)[None, :] + 1)
    return relative + subnormal


@pytest.fixture
def compressed(rng):
    return make_compressed(rng)


def export(ds, tmp_path, name="out.btf", **kwargs):
    path = tmp_path / name
    export_dfmf(ds, path, **kwargs)
    return path


# ---------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("scalar", SCALARS)
def test_export_import_export_is_byte_identical(compressed, tmp_path, scalar):
    first = export(compressed, tmp_path, "first.btf", scalar=scalar)
    second = export(import_dfmf(first), tmp_path, "second.btf", scalar=scalar)
    assert first.read_bytes() == second.read_bytes()


@pytest.mark.parametrize("scalar", SCALARS)
def test_imported_reconstruction_matches_the_original(compressed, tmp_path, scalar):
    imported = import_dfmf(export(compressed, tmp_path, scalar=scalar))
    error = np.abs(reconstruct(imported) - reconstruct(compressed))
    bound = rounding_bound(compressed, scalar)
    assert (error <= bound).all(), float((error / bound).max())
    # The bound is tight enough to mean something: it is well below the values themselves.
    assert bound.max() < 1e-2 * np.abs(reconstruct(compressed)).max()
    assert imported.attrs["dfmf_factorization"] == "joint"
    assert imported["U"].dims == ("view", "light", "channel", "component")
    assert imported["V"].dims == ("y", "x", "component")
    assert imported["mean"].dims == ("view", "light", "channel")


@pytest.mark.parametrize("scalar", SCALARS)
def test_imported_factors_keep_the_contract(compressed, tmp_path, scalar):
    path = export(compressed, tmp_path, scalar=scalar)
    verbatim = import_dfmf(path)
    U, S, V, _ = factors(verbatim)
    # Stored factors: orthonormal to the file's precision (each entry rounded once, V also divided by fl(S)).
    assert orthonormality_error(U) <= tol(scalar, 2) + orthonormality_error(factors(compressed)[0])
    assert orthonormality_error(V) <= tol(scalar, 4) + orthonormality_error(factors(compressed)[2])
    assert np.all(np.diff(S) <= 0)

    refactored = import_dfmf(path, orthonormalize=True)
    U2, S2, V2, _ = factors(refactored)
    assert refactored.attrs["dfmf_factorization"] == "refactored"
    assert U2.shape[1] == K  # the three channels' copies of SxV collapse back to rank k
    assert orthonormality_error(U2) < tol(np.float64, 8 * np.sqrt(M))
    assert orthonormality_error(V2) < tol(np.float64, 8 * np.sqrt(N))
    assert np.all(np.diff(S2) <= 0)
    scale = np.abs(reconstruct(verbatim)).max()
    np.testing.assert_allclose(reconstruct(refactored), reconstruct(verbatim), rtol=0,
                               atol=tol(np.float64, 64 * np.sqrt(M * N)) * scale)


def test_imported_dataset_survives_zarr(compressed, tmp_path):
    """Compressed BTFs live on Zarr: an imported one stored there and opened lazily exports the same bytes."""
    first = export(compressed, tmp_path, "first.btf", scalar="float16")
    import_dfmf(first).to_zarr(tmp_path / "c.zarr", zarr_format=3, consolidated=False)
    lazy = xr.open_zarr(tmp_path / "c.zarr", consolidated=False)
    assert lazy["U"].dtype == np.float64
    assert export(lazy, tmp_path, "second.btf", scalar="float16").read_bytes() == first.read_bytes()


def test_coordinates_and_attrs_survive(compressed, tmp_path):
    compressed.attrs["cosine_in_data"] = True
    imported = import_dfmf(export(compressed, tmp_path))
    for name in ("view_theta", "view_phi", "light_theta", "light_phi"):
        # Stored as float32 radians: equal to float32 rounding of the angle.
        np.testing.assert_allclose(imported[name].values, compressed[name].values, rtol=tol(np.float32),
                                   atol=tol(np.float32) * 360)
    assert list(imported["channel"].values) == ["R", "G", "B"]
    assert imported.attrs["cosine_in_data"] is True
    assert imported.attrs["value_transform"] == "none"
    assert imported.attrs["row_order"] == "view,light,channel"
    assert imported.sizes == {"view": N_VIEW, "light": N_LIGHT, "channel": N_CHANNEL, "component": K,
                              "y": NY, "x": NX}


def test_cosine_flag_from_compress_raw_attrs(compressed, tmp_path):
    """btfdist.compress keeps the raw store's attributes in attrs["raw_attrs"]: the cosine flag comes from there."""
    compressed.attrs["raw_attrs"] = {"cosine_in_data": True, "sampling": "custom"}
    data = export(compressed, tmp_path).read_bytes()
    assert struct.unpack_from("<I", data, 10 + 4 + 4 + 240 + 16)[0] == 1
    assert import_dfmf(tmp_path / "out.btf").attrs["cosine_in_data"] is True


def test_header_strings_are_carried_through_attrs(compressed, tmp_path):
    compressed.attrs.update(dfmf_measurement_setup="gonioreflectometer", dfmf_ppmm=12.5,
                            dfmf_xml="<measurement id='7'/>", dfmf_rgb_scale_factor=[1.0, 0.5, 2.0])
    first = export(compressed, tmp_path, "first.btf")
    imported = import_dfmf(first)
    assert imported.attrs["dfmf_measurement_setup"] == "gonioreflectometer"
    assert imported.attrs["dfmf_ppmm"] == 12.5
    assert imported.attrs["dfmf_xml"] == "<measurement id='7'/>"
    assert imported.attrs["dfmf_rgb_scale_factor"] == [1.0, 0.5, 2.0]
    assert export(imported, tmp_path, "second.btf").read_bytes() == first.read_bytes()


# ---------------------------------------------------------------------------------------------- byte layout


@pytest.mark.parametrize("scalar", SCALARS)
def test_byte_layout_field_by_field(compressed, tmp_path, scalar):
    """Walk the file as btflib's format description lays it out, independently of our reader."""
    data = export(compressed, tmp_path, scalar=scalar).read_bytes()
    size = np.dtype(scalar).itemsize
    assert data[:10] == b"!DFMF08FCR"
    meta_size, version = struct.unpack_from("<II", data, 10)
    assert version == 4
    pos = 18
    assert data[pos:pos + 240] == b"\0" * 240  # no measurement strings given
    pos += 240
    ppmm, *rgb_scale, cosine, xml_size = struct.unpack_from("<f3fII", data, pos)
    assert (ppmm, rgb_scale, cosine) == (1.0, [1.0, 1.0, 1.0], 0)
    pos += 24 + xml_size
    (n_channel,) = struct.unpack_from("<I", data, pos)
    pos += 4
    names = []
    for _ in range(n_channel):
        (length,) = struct.unpack_from("<I", data, pos)
        names.append(data[pos + 4:pos + 4 + length])
        pos += 4 + length
    assert names == [b"R", b"G", b"B"]
    assert pos - 10 == meta_size

    (n_view,) = struct.unpack_from("<I", data, pos)
    pos += 4
    assert n_view == N_VIEW
    for v in range(n_view):
        theta, phi, n_light = struct.unpack_from("<ffI", data, pos)
        assert n_light == N_LIGHT
        assert theta == np.float32(np.deg2rad(compressed["view_theta"].values[v]))
        assert phi == np.float32(np.deg2rad(compressed["view_phi"].values[v]))
        lights = np.frombuffer(data, "<f4", 2 * n_light, pos + 12).reshape(n_light, 2)
        np.testing.assert_array_equal(lights[:, 0], np.deg2rad(compressed["light_theta"].values).astype(np.float32))
        np.testing.assert_array_equal(lights[:, 1], np.deg2rad(compressed["light_phi"].values).astype(np.float32))
        pos += 12 + 8 * n_light
    assert struct.unpack_from("<III", data, pos) == (NX, NY, 0)  # width, height, no rotations
    pos += 12
    n_components, color_model = struct.unpack_from("<Ii", data, pos)
    assert (n_components, color_model) == (K + 1, 0)
    pos += 8 + 12 + 36

    U, S, V, mean = factors(compressed)
    dtype = np.dtype(scalar).newbyteorder("<")
    rows = N_VIEW * N_LIGHT
    for c in range(N_CHANNEL):
        assert struct.unpack_from("<BIII", data, pos) == (size, K + 1, rows, N)
        pos += 13
        s_file = np.frombuffer(data, dtype, K + 1, pos)
        pos += size * (K + 1)
        u_file = np.frombuffer(data, dtype, rows * (K + 1), pos).reshape(rows, K + 1)
        pos += size * rows * (K + 1)
        sxv_file = np.frombuffer(data, dtype, N * (K + 1), pos).reshape(N, K + 1)
        pos += size * N * (K + 1)
        # Exactly the casts of the exported factors: mean first, then channel c's rows (lights fastest).
        np.testing.assert_array_equal(s_file, np.concatenate([[1.0], S]).astype(dtype))
        np.testing.assert_array_equal(u_file[:, 0], mean[c::N_CHANNEL].astype(dtype))
        np.testing.assert_array_equal(u_file[:, 1:], U[c::N_CHANNEL].astype(dtype))
        np.testing.assert_array_equal(sxv_file[:, 0], np.ones(N, dtype))
        np.testing.assert_array_equal(sxv_file[:, 1:], (V * S).astype(dtype))
    assert pos == len(data)


# ---------------------------------------------------------------------------------------------- pysmtb


@pytest.mark.parametrize("scalar", SCALARS)
def test_pysmtb_reads_what_we_write(compressed, tmp_path, scalar):
    btf = pytest.importorskip("pysmtb.btf")
    path = export(compressed, tmp_path, scalar=scalar)
    meta, data = btf.read_ubo_btf_dfmf(str(path))
    assert (meta.num_views, meta.num_lights, meta.width, meta.height) == (N_VIEW, N_LIGHT, NX, NY)
    assert meta.num_channels == N_CHANNEL and meta.channel_names == [b"R", b"G", b"B"]
    assert (meta.num_components, meta.color_model, meta.num_rotations) == (K + 1, 0, 0)
    assert meta.cosine_in_data == 0

    # Directions: pysmtb converts (theta, phi) in radians to unit vectors.
    theta, phi = (np.deg2rad(compressed[name].values) for name in ("view_theta", "view_phi"))
    expected = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
    np.testing.assert_allclose(np.array(meta.views_3d, dtype=np.float64), expected, atol=tol(np.float32, 4))

    ours = dfmf._read(path)
    recon = reconstruct(compressed)
    imported = reconstruct(import_dfmf(path))
    bound = rounding_bound(compressed, scalar)
    for c in range(N_CHANNEL):
        # Value for value the same stored numbers ...
        for name in ("S", "U", "SxV"):
            theirs = np.asarray(getattr(data, name)[c])
            assert theirs.dtype == np.dtype(scalar)
            np.testing.assert_array_equal(theirs, getattr(ours.channels[c], name))
        # ... decoded as btflib does (U @ SxV^T), they give the original channel within the rounding bound,
        decoded = data.U[c].astype(np.float64) @ data.SxV[c].astype(np.float64).T
        assert (np.abs(decoded - recon[c::N_CHANNEL]) <= bound[c::N_CHANNEL]).all()
        # ... and the channel of our imported Dataset to float64 rounding.
        np.testing.assert_allclose(decoded, imported[c::N_CHANNEL], rtol=0,
                                   atol=tol(np.float64, 16 * K) * np.abs(decoded).max())


# ---------------------------------------------------------------------------------------------- log values


def test_log_transform_is_a_label_of_the_dataset(rng, tmp_path):
    ds = make_compressed(rng, attrs={"value_transform": LOG_TRANSFORM})
    path = export(ds, tmp_path, "log.btf")
    btf = pytest.importorskip("pysmtb.btf")
    meta, _ = btf.read_ubo_btf_dfmf(str(path))
    assert meta.color_model == 12  # btflib's SIMPLE_LOG: decoded as exp(value) - 1e-5
    imported = import_dfmf(path)
    assert imported.attrs["value_transform"] == LOG_TRANSFORM
    assert (np.abs(reconstruct(imported) - reconstruct(ds)) <= rounding_bound(ds, "float32")).all()
    again = export(imported, tmp_path, "again.btf")
    assert again.read_bytes() == path.read_bytes()
    # An explicit flag that agrees is accepted and changes nothing.
    assert export(ds, tmp_path, "flag.btf", log_transform=True).read_bytes() == path.read_bytes()


def test_log_transform_never_relabels_linear_factors(compressed, rng, tmp_path):
    with pytest.raises(ValueError, match="does not take logarithms"):
        export(compressed, tmp_path, "a.btf", log_transform=True)
    with pytest.raises(ValueError, match="does not take logarithms"):
        export(make_compressed(rng, attrs={"value_transform": LOG_TRANSFORM}), tmp_path, "b.btf",
               log_transform=False)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------- foreign files


def foreign_file(rng, ks=(3, 2, 4), *, color_model=0, color_mean=(0, 0, 0), color_transform=None,
                 scalar="float32"):
    """A per-channel factorization as Bonn writes it: each channel its own U, S, SxV, no mean component."""
    dtype = np.dtype(scalar)
    rows = N_VIEW * N_LIGHT
    channels = []
    for k in ks:
        U = random_orthonormal(rng, rows, k)
        S = np.sort(rng.uniform(1, 10, k))[::-1]
        SxV = random_orthonormal(rng, N, k) * S + rng.uniform(0.1, 1.0)  # not centred: the mean is in there
        channels.append(dfmf._Channel(S.astype(dtype), U.astype(dtype), SxV.astype(dtype)))
    return dfmf._DFMF(
        view_dirs=np.deg2rad(rng.uniform(0, 75, (N_VIEW, 2))).astype(np.float32),
        light_dirs=np.deg2rad(rng.uniform(0, 75, (N_LIGHT, 2))).astype(np.float32),
        width=NX, height=NY, channel_names=[b"Y", b"U", b"V"] if color_model in (1, 3) else [b"R", b"G", b"B"],
        channels=channels, color_model=color_model, color_mean=np.asarray(color_mean, np.float32),
        color_transform=np.eye(3, dtype=np.float32) if color_transform is None
        else np.asarray(color_transform, np.float32),
    )


def write(f, path):
    with open(path, "wb") as fh:
        dfmf._write(fh, f)
    return path


def decode_btflib(f):
    """The (rows x channels, texels) RGB matrix that btflib's decode + undecorrelate give, in float64."""
    stored = np.stack([ch.U.astype(np.float64) @ ch.SxV.astype(np.float64).T for ch in f.channels], axis=-1)
    if f.color_model == 1:
        yuv2rgb = np.array([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]])
        stored = stored @ yuv2rgb.T
    elif f.color_model == 3:
        stored = stored @ f.color_transform.astype(np.float64) + f.color_mean.astype(np.float64)
    # (rows, texels, channel) -> rows (view, light, channel), columns texels
    return stored.transpose(0, 2, 1).reshape(-1, N)


@pytest.mark.parametrize("color_model", [0, 1, 3], ids=["rgb", "yuv", "pca"])
def test_per_channel_file_is_refactored_jointly(rng, tmp_path, color_model):
    transform = random_orthonormal(rng, 3, 3) if color_model == 3 else np.eye(3)
    f = foreign_file(rng, color_model=color_model, color_mean=(0.1, 0.2, 0.3), color_transform=transform)
    imported = import_dfmf(write(f, tmp_path / "bonn.btf"))
    U, S, V, _ = factors(imported)
    assert imported.attrs["dfmf_factorization"] == "refactored"
    assert orthonormality_error(U) < tol(np.float64, 8 * np.sqrt(M))
    assert orthonormality_error(V) < tol(np.float64, 8 * np.sqrt(N))
    assert np.all(np.diff(S) <= 0) and U.shape[1] <= sum(ch.S.size for ch in f.channels)
    expected = decode_btflib(f)
    np.testing.assert_allclose(reconstruct(imported), expected, rtol=0,
                               atol=tol(np.float64, 64 * np.sqrt(M * N)) * np.abs(expected).max())
    # The mean is the row mean of the reconstruction, as the contract defines it.
    np.testing.assert_allclose(factors(imported)[3], expected.mean(axis=1), rtol=0,
                               atol=tol(np.float64, 64 * np.sqrt(N)) * np.abs(expected).max())
    if color_model:
        assert list(imported["channel"].values) == ["R", "G", "B"]


def test_rotations_are_carried_through(rng, tmp_path, compressed):
    first = export(compressed, tmp_path, "first.btf")
    f = dfmf._read(first)
    f.rotations = rng.standard_normal((2, 3, 3)).astype(np.float32)
    with_rotations = write(f, tmp_path / "rot.btf")
    imported = import_dfmf(with_rotations)
    np.testing.assert_array_equal(imported["dfmf_rotations"].values, f.rotations)
    assert export(imported, tmp_path, "again.btf").read_bytes() == with_rotations.read_bytes()


# ---------------------------------------------------------------------------------------------- bad files


def error_for(path) -> DFMFError:
    with pytest.raises(DFMFError) as info:
        import_dfmf(path)
    assert f"byte {info.value.offset}:" in str(info.value) and str(path) in str(info.value)
    return info.value


@pytest.mark.parametrize("keep", [5, 12, 100, 500, -1], ids=["signature", "meta-size", "meta", "views", "data"])
def test_truncated_file(compressed, tmp_path, keep):
    data = export(compressed, tmp_path).read_bytes()
    cut = tmp_path / "cut.btf"
    cut.write_bytes(data[:keep])
    err = error_for(cut)
    assert "truncated file" in err.cause
    assert err.offset <= len(data[:keep])


def test_wrong_signature(compressed, tmp_path):
    path = export(compressed, tmp_path)
    path.write_bytes(b"!FMF12FCER" + path.read_bytes()[10:])
    err = error_for(path)
    assert err.offset == 0 and "not a Bonn DFMF file" in err.cause


@pytest.mark.parametrize("version", [0, 5, 2**31])
def test_wrong_version(compressed, tmp_path, version):
    path = export(compressed, tmp_path)
    data = bytearray(path.read_bytes())
    data[14:18] = struct.pack("<I", version)
    path.write_bytes(bytes(data))
    err = error_for(path)
    assert err.offset == 14 and f"unsupported meta block version {version}" in err.cause


def test_wrong_meta_size(compressed, tmp_path):
    path = export(compressed, tmp_path)
    data = bytearray(path.read_bytes())
    (size,) = struct.unpack_from("<I", data, 10)
    data[10:14] = struct.pack("<I", size + 4)
    path.write_bytes(bytes(data))
    err = error_for(path)
    assert err.offset == 10 and f"size field says {size + 4} bytes" in err.cause and f"{size} bytes long" in err.cause


def test_wrong_scalar_size_and_trailing_bytes(compressed, tmp_path):
    path = export(compressed, tmp_path)
    data = path.read_bytes()
    first_channel = dfmf._read(path).offsets["color_model"] + 4 + 12 + 36
    assert data[first_channel] == 4
    bad = tmp_path / "bad.btf"
    bad.write_bytes(data[:first_channel] + b"\x03" + data[first_channel + 1:])
    err = error_for(bad)
    assert err.offset == first_channel and "unsupported scalar size 3" in err.cause
    bad.write_bytes(data + b"\0\0")
    err = error_for(bad)
    assert err.offset == len(data) and "2 unexpected bytes" in err.cause


def test_unsupported_colour_model_names_its_field(rng, tmp_path):
    path = write(foreign_file(rng, color_model=9), tmp_path / "ylog.btf")
    err = error_for(path)
    assert "colour model 9 is not supported" in err.cause
    assert struct.unpack_from("<i", path.read_bytes(), err.offset)[0] == 9


def test_views_with_different_lights_are_refused(compressed, tmp_path):
    path = export(compressed, tmp_path)
    f = dfmf._read(path)
    data = bytearray(path.read_bytes())
    second_view = 10 + 4 + struct.unpack_from("<I", data, 10)[0] + 12 + 8 * N_LIGHT  # after view count and view 0
    data[second_view + 12:second_view + 16] = struct.pack("<f", f.light_dirs[0, 0] + 0.5)
    path.write_bytes(bytes(data))
    err = error_for(path)
    assert "view 1 has other light directions" in err.cause and err.offset == second_view + 8


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        import_dfmf(tmp_path / "nothing.btf")


# ---------------------------------------------------------------------------------------------- safe writes


def test_existing_output_is_refused_without_overwrite(compressed, rng, tmp_path):
    path = export(compressed, tmp_path)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        export_dfmf(make_compressed(rng), path)
    assert path.read_bytes() == before
    export_dfmf(make_compressed(rng), path, overwrite=True)
    assert path.read_bytes() != before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.btf"]


def test_failed_export_writes_nothing(rng, tmp_path):
    too_big = make_compressed(rng, mean_scale=1e5)  # mean beyond float16's 65504
    with pytest.raises(ValueError, match="beyond the largest float16"):
        export(too_big, tmp_path, scalar="float16")
    export(too_big, tmp_path, "wide.btf", scalar="float32")  # fine in float32
    nan = make_compressed(rng)
    nan["V"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="V holds non-finite"):
        export(nan, tmp_path)
    with pytest.raises(ValueError, match="compressed BTF has no V"):  # btfdist.model.compressed's check
        export(nan.drop_vars("V"), tmp_path)
    with pytest.raises(ValueError, match="scalar must be one of"):
        export(nan, tmp_path, scalar="int8")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wide.btf"]


def test_write_goes_through_a_temporary_sibling(compressed, tmp_path, monkeypatch):
    path = export(compressed, tmp_path)
    before = path.read_bytes()
    replaced = []
    real_replace = os.replace
    monkeypatch.setattr(dfmf.os, "replace", lambda src, dst: (replaced.append((src, dst)), real_replace(src, dst)))
    export_dfmf(compressed, path, overwrite=True)
    (src, dst), = replaced
    src = Path(src)  # written in a hidden folder beside the target, then renamed onto it
    assert src.parent.parent == tmp_path and src.parent.name.startswith(".out.btf.partial-")
    assert dst == path and path.read_bytes() == before

    def broken(fh, f):
        fh.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(dfmf, "_write", broken)
    with pytest.raises(OSError, match="disk full"):
        export_dfmf(compressed, path, overwrite=True)
    assert path.read_bytes() == before  # the old file is untouched ...
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.btf"]  # ... and no temporary is left


def _per_channel_ycocg(rng, ranks=(3, 2, 1)):
    """A per-channel YCoCg compressed BTF (each channel its own k) of known factors."""
    from btfdist.model.percolor import per_channel_dataset

    parts = {}
    for name, k in zip(("Y", "Co", "Cg"), ranks):
        U = random_orthonormal(rng, N_VIEW * N_LIGHT, k).reshape(N_VIEW, N_LIGHT, 1, k)
        V = random_orthonormal(rng, N, k, centred=True).reshape(NY, NX, k)
        parts[name] = xr.Dataset(
            {"U": (("view", "light", "channel", "component"), U), "S": (("component",), np.linspace(3, 1, k)),
             "V": (("y", "x", "component"), V), "mean": (("view", "light", "channel"), rng.uniform(0, 1, (N_VIEW, N_LIGHT, 1)))},
            coords={"view_theta": ("view", np.linspace(0, 60, N_VIEW)), "view_phi": ("view", np.zeros(N_VIEW)),
                    "light_theta": ("light", np.linspace(0, 60, N_LIGHT)), "light_phi": ("light", np.linspace(0, 180, N_LIGHT)),
                    "y": np.arange(NY), "x": np.arange(NX)})
    return per_channel_dataset(parts, "ycocg", {})


def test_a_per_channel_ycocg_btf_exports_as_colour_model_4(tmp_path):
    # Issue 19 item 17: export-dfmf refused YCoCg outputs, though DFMF has a YCoCg colour model (btflib's 4).
    btf = pytest.importorskip("pysmtb.btf")
    from btfdist.model.decode import decode

    comp = _per_channel_ycocg(np.random.default_rng(4))
    path = export_dfmf(comp, tmp_path / "ycocg.btf")
    meta, data = btf.read_ubo_btf_dfmf(str(path))
    assert meta.color_model == 4 and meta.channel_names == [b"Y", b"Co", b"Cg"]
    assert (meta.num_views, meta.num_lights, meta.width, meta.height) == (N_VIEW, N_LIGHT, NX, NY)
    stored = []
    for c, (name, k) in enumerate(zip(("Y", "Co", "Cg"), (3, 2, 1))):
        # Each channel its own k: S = [1, S_c], U = [mean_c, U_c], SxV = [1, V_c S_c].
        assert np.asarray(data.S[c]).shape == (k + 1,)
        decoded = np.asarray(data.U[c], np.float64) @ np.asarray(data.SxV[c], np.float64).T   # (rows, texels)
        U, S, V = (comp[f"{v}_{name}"].values for v in ("U", "S", "V"))
        expected = comp[f"mean_{name}"].values.reshape(-1, 1) + U.reshape(-1, k) @ (V.reshape(N, k) * S).T
        np.testing.assert_allclose(decoded, expected, rtol=0, atol=tol(np.float32, 20))
        stored.append(decoded)
    # btflib's model 4 turns (Y, Co, Cg) into RGB: R = Y + Co - Cg, G = Y + Cg, B = Y - Co - Cg; that is the
    # RGB BTF the per-channel model decodes to.
    Y, Co, Cg = stored
    rgb = np.stack([Y + Co - Cg, Y + Cg, Y - Co - Cg], axis=1).reshape(N_VIEW, N_LIGHT, 3, NY, NX)
    np.testing.assert_allclose(rgb, decode(comp).values, rtol=0, atol=tol(np.float32, 50))
    # And import reads it back to the same RGB BTF.
    np.testing.assert_allclose(decode(import_dfmf(path)).values, decode(comp).values, rtol=0, atol=tol(np.float32, 50))
