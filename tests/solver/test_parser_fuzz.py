"""The Middlebury and COLMAP text parsers on 10,000 generated inputs: a result, or an InputError."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from volrecon.errors import InputError
from volrecon.formats.colmap import COLMAP_MODELS, parse_colmap_cameras, parse_colmap_images
from volrecon.formats.middlebury import parse_middlebury_par

FUZZ = settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Tokens that reach past the first checks: numbers of every kind, model names, words.
NUMBER = st.one_of(st.integers(-3, 2 ** 33).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.sampled_from(["0", "1", "-0", "1e400", "nan", "inf", "0x10", "1,5", "", "--1"]))
TOKEN = st.one_of(NUMBER, st.sampled_from(sorted(COLMAP_MODELS) + ["FISHEYE", "#", "img.png", "a b"]),
                  st.text(max_size=6))


def lines_of(tokens, max_fields):
    line = st.lists(tokens, min_size=0, max_size=max_fields).map(" ".join)
    return st.lists(line, max_size=8).map("\n".join)


def accepts_or_refuses(parse, text):
    try:
        out = parse(text)
    except InputError:
        return None
    return out


@FUZZ
@given(st.one_of(st.text(max_size=400), lines_of(TOKEN, 24)))
def test_middlebury_parser(text):
    rows = accepts_or_refuses(parse_middlebury_par, text)
    for name, K, E in rows or []:
        assert np.all(np.isfinite(K)) and np.all(np.isfinite(E)) and K[0, 0] > 0


@FUZZ
@given(st.one_of(st.text(max_size=400), lines_of(TOKEN, 14)))
def test_colmap_cameras_parser(text):
    cams = accepts_or_refuses(parse_colmap_cameras, text)
    for K, w, h, _ in (cams or {}).values():
        assert np.all(np.isfinite(K)) and w >= 1 and h >= 1


@FUZZ
@given(st.one_of(st.text(max_size=400), lines_of(TOKEN, 14)))
def test_colmap_images_parser(text):
    rows = accepts_or_refuses(parse_colmap_images, text)
    for name, cid, E in rows or []:
        R = E[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(sorted(COLMAP_MODELS)), st.lists(NUMBER, min_size=2, max_size=10)),
                max_size=4))
def test_colmap_cameras_parser_on_well_formed_heads(cameras):
    text = "\n".join(f"{i} {model} {' '.join(fields)}" for i, (model, fields) in enumerate(cameras))
    accepts_or_refuses(parse_colmap_cameras, text)


def test_the_fuzzed_parsers_still_read_good_files():
    cams = parse_colmap_cameras("# c\n1 SIMPLE_RADIAL 640 480 500 320 240 0\n2 PINHOLE 10 10 5 6 5 5\n")
    assert cams[1][0][0, 0] == 500 and cams[2][0][1, 1] == 6
    rows = parse_colmap_images("1 1 0 0 0 0.5 0 2 1 my image.png\n\n")
    assert rows[0][0] == "my image.png" and rows[0][1] == 1 and rows[0][2][2, 3] == 2
    par = parse_middlebury_par("1\nim.png 3 0 1 0 3 1 0 0 1 1 0 0 0 1 0 0 0 1 0.1 0.2 0.3\n")
    assert par[0][0] == "im.png" and par[0][2][0, 3] == pytest.approx(0.1)
    with pytest.raises(InputError, match="line 2"):
        parse_colmap_cameras("# c\n1 PINHOLE 640 480 500 500 320\n")
    with pytest.raises(InputError, match="no direction"):
        parse_colmap_images("1 0 0 0 0 0 0 0 1 a.png\n")
