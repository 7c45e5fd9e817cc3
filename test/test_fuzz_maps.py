"""Fuzzed map readers: PNG maps, ``.npy`` and in-memory DSM arrays, GeoTIFF pairs (issue 16, item 4).

A damaged map either opens and reads (windows, regions, heights) or raises the project's error
naming the file: :class:`AnyVisLocFormatError` for what the reference JSON points at,
:class:`RefMapError` for a raster GDAL or OpenCV cannot use.  Headers that claim huge sizes are
refused before anything is allocated or cached.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from hypothesis import given, settings
from hypothesis import strategies as st
from rasterio.transform import Affine

from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import MapMode, write_reference
from anyvisloc_ros.data.maps import open_anyvisloc
from anyvisloc_ros.errors import AnyVisLocFormatError, RefMapError
from fuzz_helpers import REFUSAL_MEMORY_BYTES, any_floats, mutated, npy_header, odd_arrays, peak_bytes

OH, OW = 24, 32
ORTHO = np.random.default_rng(1).integers(0, 256, (OH, OW, 3), dtype=np.uint8)
DSM = (100.0 + np.add.outer(np.arange(12) * -0.5, np.arange(16) * 2.0)).astype(np.float32)


def _scene(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(folder / 'aerial_map.png'), cv2.cvtColor(ORTHO, cv2.COLOR_RGB2BGR))
    np.save(folder / 'aerial_dsm.npy', DSM)
    mode = MapMode(name='aerial', map_path=folder / 'aerial_map.png', dsm_path=folder / 'aerial_dsm.npy',
                   map_resolution=(0.5, 0.5), dsm_resolution=(1.0, 1.0), dsm_origin_local=(0.25, 0.25))
    write_reference(folder, 7, {'aerial': mode})
    return folder


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Path:
    return _scene(tmp_path_factory.mktemp('fuzz_maps') / 'scene')


def _exercise(m: ReferenceMap) -> tuple[np.ndarray, np.ndarray]:
    """Every read a localizer makes: a pixel window, ortho and DSM regions, point heights."""
    win = m.read_ortho(-2, -2, OW + 4, OH + 4)
    img, _ = m.read_ortho_region(-1.0, -13.0, 17.0, 1.0, 1.3)    # the map, and a margin around it
    dsm, _ = m.read_dsm_region(-1.0, -13.0, 17.0, 1.0, 1.3)
    h = m.dsm_height(np.array([[1.0, -1.0], [5.5, -4.25], [1e9, 0.0]]))
    assert win.dtype == np.uint8 and img.dtype == np.uint8 and dsm.dtype == np.float32
    assert np.isnan(h[2])            # outside the DSM
    return win, h


def _open_or_refuse(scene: Path, **kw) -> ReferenceMap | None:
    try:
        m = open_anyvisloc(scene, **kw)
        _exercise(m)
        return m
    except AnyVisLocFormatError as e:
        assert str(e).startswith(str(scene / 'L07_reference.json')), str(e)
    except RefMapError as e:
        assert str(scene) in str(e), str(e)
    return None


# -- PNG maps ---------------------------------------------------------------------------------

@pytest.mark.timeout(180)
@settings(max_examples=120)
@given(data=st.data(), memmap=st.booleans())
def test_damaged_png_map_reads_or_is_refused(tmp_path_factory, data, memmap):
    scene = _scene(tmp_path_factory.mktemp('png'))
    raw = (scene / 'aerial_map.png').read_bytes()
    (scene / 'aerial_map.png').write_bytes(data.draw(mutated(raw)))
    m = _open_or_refuse(scene, memmap_threshold_px=0 if memmap else 10**9, cache_dir=scene / 'cache')
    if m is not None:
        assert m.ortho.shape == (OH, OW)


def _png(width: int, height: int, idat: bytes = b'') -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack('>I', len(body)) + kind + body + struct.pack('>I', zlib.crc32(kind + body))
    ihdr = struct.pack('>IIBBBBB', width, height, 8, 2, 0, 0, 0)
    return b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', ihdr) + chunk(b'IDAT', idat or zlib.compress(b'\0' * 64)) + \
        chunk(b'IEND', b'')


@pytest.mark.timeout(60)
@settings(max_examples=20)
@given(side=st.sampled_from([(10**6, 10**6), (2**31 - 1, 1), (1, 2**31 - 1), (60_000, 60_000)]),
       memmap=st.booleans())
def test_a_png_header_claiming_gigapixels_is_refused_before_allocating(tmp_path_factory, side, memmap):
    scene = _scene(tmp_path_factory.mktemp('bigpng'))
    (scene / 'aerial_map.png').write_bytes(_png(*side))
    with peak_bytes() as peak:
        with pytest.raises(RefMapError, match='aerial_map.png: (the PNG header says|cannot open)'):
            open_anyvisloc(scene, memmap_threshold_px=0 if memmap else 10**9, cache_dir=scene / 'cache')
    assert peak.bytes < REFUSAL_MEMORY_BYTES
    assert not (scene / 'cache').exists() or not any((scene / 'cache').iterdir())   # nothing cached


# -- DSM arrays ---------------------------------------------------------------------------------

DSM_FIELD = 'modes.aerial.dsm_path'


@pytest.mark.timeout(120)
@settings(max_examples=150)
@given(value=odd_arrays(max_side=20))
def test_any_npy_dsm_opens_and_reads_or_is_refused_naming_the_field(scene, value):
    np.save(scene / 'aerial_dsm.npy', value)
    try:
        _exercise(open_anyvisloc(scene))
    except AnyVisLocFormatError as e:
        assert e.field == DSM_FIELD and str(e).startswith(str(scene)), str(e)
    finally:
        np.save(scene / 'aerial_dsm.npy', DSM)


@pytest.mark.timeout(120)
@settings(max_examples=120)
@given(data=st.data())
def test_damaged_npy_dsm_reads_or_is_refused_naming_the_field(scene, data):
    buf = (scene / 'aerial_dsm.npy').read_bytes()
    try:
        (scene / 'aerial_dsm.npy').write_bytes(data.draw(mutated(buf)))
        try:
            m = open_anyvisloc(scene)
        except AnyVisLocFormatError as e:
            assert e.field == DSM_FIELD, str(e)
        else:
            _exercise(m)
    finally:
        (scene / 'aerial_dsm.npy').write_bytes(buf)


@pytest.mark.parametrize('shape, dtype', [((10**6, 10**6), '<f4'), ((2**40, 1), '<f8'), ((1, 2**62 // 8), '<f8')])
def test_a_npy_dsm_header_claiming_terabytes_is_refused_before_allocating(scene, shape, dtype):
    buf = (scene / 'aerial_dsm.npy').read_bytes()
    try:
        (scene / 'aerial_dsm.npy').write_bytes(npy_header(shape, dtype) + b'\0' * 4096)
        with peak_bytes() as peak:
            with pytest.raises(AnyVisLocFormatError) as info:
                open_anyvisloc(scene)
        assert info.value.field == DSM_FIELD
        assert peak.bytes < REFUSAL_MEMORY_BYTES
    finally:
        (scene / 'aerial_dsm.npy').write_bytes(buf)


def test_a_dsm_that_is_an_archive_or_empty_is_refused(scene):
    buf = (scene / 'aerial_dsm.npy').read_bytes()
    try:
        for content in (b'', None, np.zeros((0, 5), np.float32), np.zeros((4, 4), np.complex64)):
            with open(scene / 'aerial_dsm.npy', 'wb') as f:
                if content is None:
                    np.savez(f, dsm=DSM)
                elif isinstance(content, bytes):
                    f.write(content)
                else:
                    np.save(f, content)
            with pytest.raises(AnyVisLocFormatError) as info:
                open_anyvisloc(scene)
            assert info.value.field == DSM_FIELD
    finally:
        (scene / 'aerial_dsm.npy').write_bytes(buf)


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(ortho=st.one_of(odd_arrays(), st.just(ORTHO)), dsm=st.one_of(odd_arrays(max_side=8), st.just(DSM)),
       res=st.one_of(any_floats, st.tuples(any_floats, any_floats)), dsm_res=any_floats,
       origin=st.tuples(any_floats, any_floats))
def test_in_memory_arrays_build_a_map_or_raise_refmaperror(ortho, dsm, res, dsm_res, origin):
    try:
        m = ReferenceMap.from_arrays(ortho, dsm, res, dsm_res, dsm_origin=origin)
    except RefMapError:
        return
    assert m.ortho.shape == ortho.shape[:2] and m.dsm.shape == dsm.shape
    h = m.dsm_height(np.array([[0.0, 0.0], [np.nan, 1.0]]))
    assert h.shape == (2,) and np.isnan(h[1])


# -- GeoTIFF pairs ------------------------------------------------------------------------------

def _write_geotiff(path: Path, data: np.ndarray, transform, nodata=None):
    bands = np.moveaxis(data, -1, 0) if data.ndim == 3 else data[None]
    with rasterio.open(path, 'w', driver='GTiff', height=bands.shape[1], width=bands.shape[2], count=bands.shape[0],
                       dtype=bands.dtype, crs='EPSG:32633', transform=transform, nodata=nodata,
                       compress='deflate', tiled=True, blockxsize=16, blockysize=16) as ds:
        ds.write(bands)


@pytest.fixture(scope='module')
def geotiffs(tmp_path_factory):
    d = tmp_path_factory.mktemp('fuzz_geotiff')
    _write_geotiff(d / 'ortho.tif', ORTHO, Affine(0.5, 0, 400000, 0, -0.5, 5000000))
    _write_geotiff(d / 'dsm.tif', DSM, Affine(1.0, 0, 400000, 0, -1.0, 5000000), nodata=-9999.0)
    return d, (d / 'ortho.tif').read_bytes(), (d / 'dsm.tif').read_bytes()


@pytest.mark.timeout(180)
@settings(max_examples=150)
@given(data=st.data(), which=st.sampled_from(['ortho', 'dsm']))
def test_damaged_geotiff_reads_or_raises_refmaperror_naming_it(geotiffs, data, which):
    d, ortho, dsm = geotiffs
    raw = {'ortho': ortho, 'dsm': dsm}
    (d / f'{which}.tif').write_bytes(data.draw(mutated(raw[which])))
    try:
        with ReferenceMap.open_geotiff(d / 'ortho.tif', d / 'dsm.tif') as m:
            _exercise(m)
    except RefMapError as e:
        assert str(d / f'{which}.tif') in str(e), str(e)   # e.g. "dsm.tif: DSM CRS ... differs from ortho.tif's"
    finally:
        (d / f'{which}.tif').write_bytes(raw[which])


def _patch_tiff_size(raw: bytes, width: int, height: int) -> bytes:
    """Rewrite ImageWidth (256) and ImageLength (257) of a little-endian classic TIFF's first IFD."""
    assert raw[:4] == b'II*\0'
    data = bytearray(raw)
    ifd = struct.unpack_from('<I', data, 4)[0]
    for i in range(struct.unpack_from('<H', data, ifd)[0]):
        e = ifd + 2 + 12 * i
        tag = struct.unpack_from('<H', data, e)[0]
        if tag in (256, 257):
            struct.pack_into('<HHII', data, e, tag, 4, 1, width if tag == 256 else height)
    return bytes(data)


@pytest.mark.timeout(120)
@pytest.mark.parametrize('which', ['ortho', 'dsm'])
def test_a_geotiff_header_claiming_gigapixels_is_refused_or_read_in_bounded_windows(geotiffs, which):
    d, ortho, dsm = geotiffs
    raw = {'ortho': ortho, 'dsm': dsm}
    (d / f'{which}.tif').write_bytes(_patch_tiff_size(raw[which], 10**6, 10**6))
    try:
        with peak_bytes() as peak:
            try:
                with ReferenceMap.open_geotiff(d / 'ortho.tif', d / 'dsm.tif') as m:
                    m.read_ortho(0, 0, 64, 64)
                    m.dsm_height(np.array([[3.0, -3.0], [400.0, -400.0]]))
                    m.read_dsm_region(0.0, -50.0, 50.0, 0.0, 1.0)
            except RefMapError as e:
                assert str(e).startswith(str(d / f'{which}.tif')), str(e)
        assert peak.bytes < REFUSAL_MEMORY_BYTES
    finally:
        (d / f'{which}.tif').write_bytes(raw[which])
