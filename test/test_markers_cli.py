"""vslam_markers: PDF pages and page size, the printed size of the markers and the scale bar, PNG resolution, size
and decoding, and bad input (exit 2, one line, no file left behind)."""

import re

import cv2
import numpy as np
import pytest
from PIL import Image

from vslam_control.cli import markers as M
from vslam_control.perception.markers import cells, dictionary

PT_PER_MM = 72.0 / 25.4
A4_PT = (210.0 * PT_PER_MM, 297.0 * PT_PER_MM)      # 595.276 x 841.890


def pdf_pages(path):
    """(number of page objects, MediaBox of each as (x0, y0, x1, y1) in points)."""
    data = path.read_bytes()
    assert data.startswith(b'%PDF-') and data.rstrip().endswith(b'%%EOF')
    n = len(re.findall(rb'/Type\s*/Page(?![A-Za-z])', data))
    boxes = [tuple(float(v) for v in b.split()) for b in re.findall(rb'/MediaBox\s*\[([^\]]*)\]', data)]
    return n, boxes


def run(capsys, *argv):
    rc = M.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out.strip().splitlines(), err.strip().splitlines()


def detect(gray, family):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary(family), params).detectMarkers(gray)
    return ([] if ids is None else [int(i) for i in ids.ravel()]), corners


# ---------------------------------------------------------------------------------------------- PDF

def test_pdf_a4_pages_and_mediabox(tmp_path, capsys):
    out = tmp_path / 'markers.pdf'
    rc, lines, err = run(capsys, '--ids', '0-19,100-103', '--size-mm', 50, '--out', out)
    assert rc == 0 and err == []
    # 50 mm black square + 2 x 6.25 mm quiet zone = 62.5 mm: 2 columns in the 190 mm between the margins (3 would
    # need 197.5 mm with the 5 mm gaps), 3 rows in 297 - 20 mm: 6 a page, 24 markers → 4 pages
    n, boxes = pdf_pages(out)
    assert n == 4 and len(boxes) == 4
    for box in boxes:
        assert box[:2] == (0.0, 0.0)
        assert box[2:] == pytest.approx(A4_PT, abs=1e-3)
    assert lines == [f'wrote {out}: 24 markers on 4 pages (a4, black square 50.0 mm)']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['markers.pdf']        # no temporary file left


# 100 mm → 125 mm with the quiet zone, ~130 mm with the caption: letter (195.9 x 248.4 mm inside the margins and
# the scale bar) holds one, A3 (277 x 389 mm) holds 2 x 2
@pytest.mark.parametrize('page, size_pt, pages', [('letter', (612.0, 792.0), 3),
                                                  ('a3', (297.0 * PT_PER_MM, 420.0 * PT_PER_MM), 1)])
def test_pdf_other_pages(tmp_path, capsys, page, size_pt, pages):
    out = tmp_path / 'm.pdf'
    rc, _, _ = run(capsys, '--ids', '0-2', '--size-mm', 100, '--page', page, '--out', out)
    assert rc == 0
    n, boxes = pdf_pages(out)
    assert n == pages and len(boxes) == pages
    assert all(box[2:] == pytest.approx(size_pt, abs=1e-3) for box in boxes)


def test_pdf_fit_one_marker_per_page(tmp_path, capsys):
    out = tmp_path / 'big.pdf'
    rc, lines, _ = run(capsys, '--ids', '100-102', '--size-mm', 200, '--page', 'fit', '--out', out)
    assert rc == 0 and '3 markers on 3 pages' in lines[0]
    n, boxes = pdf_pages(out)
    assert n == 3
    # 36h11: 8 cells, quiet zone 25 mm a side → 250 mm, plus the two 10 mm margins
    quiet = 200.0 * 10 / 8
    for box in boxes:
        assert box[2] == pytest.approx((quiet + 20.0) * PT_PER_MM, abs=1e-3)
        assert (quiet + 20.0 + 5.0) * PT_PER_MM < box[3] < (quiet + 60.0) * PT_PER_MM   # caption and scale bar


def render_page(argv, dpi):
    """The first page as the PDF draws it, rasterised by Agg: grey image, page height [px]."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    req = M.validate(M.build_parser().parse_args([str(a) for a in argv]))
    fig = next(M.page_figures(req, M.pdf_layout(req)))
    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return rgba[:, :, 0].copy()


def test_pdf_markers_and_scale_bar_have_true_size(tmp_path):
    dpi = 254                                   # 10 px per mm
    gray = render_page(['--ids', '0-19,100-103', '--size-mm', 50, '--out', tmp_path / 'm.pdf'], dpi)
    assert gray.shape == (2970, 2100)
    ids, corners = detect(gray, 'apriltag_36h11')
    assert sorted(ids) == [0, 1, 2, 3, 4, 5]                    # the first page, every marker decodable
    for c in corners:
        c = c.reshape(4, 2)
        sides_mm = np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1) / 10.0
        assert sides_mm == pytest.approx(50.0, abs=0.15)
    # the scale bar: 100 mm from the left margin, 10 mm above the bottom edge (0.8 mm high), ticks 0.2 mm wide
    row = gray[2970 - 104, :1120]              # left of the label, which starts 3 mm after the bar
    dark = np.flatnonzero(row < 128)
    assert dark.size > 0
    assert (dark.max() - dark.min() + 1) / 10.0 == pytest.approx(100.2, abs=0.15)
    assert dark.min() / 10.0 == pytest.approx(10.0 - 0.1, abs=0.15)


# ---------------------------------------------------------------------------------------------- PNG

@pytest.mark.parametrize('family, marker_id', [('apriltag_36h11', 7), ('aruco_4x4_1000', 999), ('aruco_original', 1023)])
def test_png_size_dpi_and_decoding(tmp_path, capsys, family, marker_id):
    size_mm, dpi = 32.0, 254                      # 320 px of black square
    out = tmp_path / 'm.png'
    rc, lines, err = run(capsys, '--ids', f'{marker_id},3', '--size-mm', size_mm, '--dpi', dpi, '--family', family,
                         '--out', out)
    assert rc == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f'm_{marker_id}.png', 'm_3.png'])
    assert len(lines) == 2 and all('1 marker' in line for line in lines)
    path = tmp_path / f'm_{marker_id}.png'
    with Image.open(path) as im:
        assert im.info['dpi'] == pytest.approx((dpi, dpi), abs=0.01)
        img = np.asarray(im.convert('L'))
    n = cells(family)
    ppc = img.shape[0] // (n + 2)
    assert img.shape == (ppc * (n + 2), ppc * (n + 2))
    # the quiet zone (one cell on each side) is white, the black border starts right inside it
    ring = np.ones(img.shape, bool)
    ring[ppc:-ppc, ppc:-ppc] = False
    assert np.all(img[ring] == 255)
    ys, xs = np.nonzero(img < 128)
    side_px = xs.max() - xs.min() + 1
    assert side_px == ys.max() - ys.min() + 1 == ppc * n
    assert abs(side_px - size_mm / 25.4 * dpi) <= ppc                      # within one cell of the request
    actual_mm = side_px / dpi * 25.4
    warned = [e for e in err if e.startswith('warning:')]
    assert bool(warned) == (abs(actual_mm - size_mm) > 0.005 * size_mm)     # reported when off by > 0.5 %
    if warned:
        assert f'{actual_mm:.2f} mm' in warned[0]
    ids, _ = detect(img, family)
    assert ids == [marker_id]


def test_png_directory_output(tmp_path, capsys):
    out = tmp_path / 'printed'
    rc, lines, _ = run(capsys, '--ids', '0-2', '--size-mm', 20, '--dpi', 300, '--out', out)
    assert rc == 0 and len(lines) == 3
    assert sorted(p.name for p in out.iterdir()) == [f'marker_apriltag_36h11_{i}.png' for i in range(3)]


def test_parse_ids_keeps_order_and_ranges():
    assert M.parse_ids('0-3, 10 ,7 - 7', 'apriltag_36h11') == (0, 1, 2, 3, 10, 7)
    assert M.parse_ids('586', 'apriltag_36h11') == (586,)


# ---------------------------------------------------------------------------------------------- bad input

BAD = [
    (['--ids', '0-5000'], ['0-5000', '0..586']),
    (['--ids', '3,3'], ['id 3', 'more than once']),
    (['--ids', '0-5,4'], ['id 4', 'more than once']),
    (['--ids', 'x'], ["'x'"]),
    (['--ids', '5-2'], ['5-2', 'empty']),
    (['--ids', ''], ['no ids']),
    (['--ids', '1,,2'], ['empty item']),
    (['--ids', '-1'], ["'-1'"]),
    (['--ids', '587'], ['id 587', '0..586']),
    (['--size-mm', '-1'], ['--size-mm', 'positive']),
    (['--size-mm', 'abc'], ['--size-mm', 'not a number']),
    (['--size-mm', 'nan'], ['--size-mm', 'finite']),
    (['--family', 'apriltag_99h99'], ['--family', "unknown marker family 'apriltag_99h99'"]),
    (['--dpi', '0'], ['--dpi']),
    (['--page', 'a5'], ['--page', "'a5'"]),
]


@pytest.mark.parametrize('ext', ['pdf', 'png'])
@pytest.mark.parametrize('change, words', BAD)
def test_bad_input_exits_2_with_one_line_and_no_file(tmp_path, capsys, ext, change, words):
    argv = {'--ids': '0-3', '--size-mm': '50', '--out': str(tmp_path / f'm.{ext}')}
    argv.update(dict(zip(change[0::2], change[1::2])))
    rc, lines, err = run(capsys, *[x for kv in argv.items() for x in kv])
    assert rc == 2
    assert lines == [] and len(err) == 1, err
    assert err[0].startswith('vslam_markers: error: ')
    for word in words:
        assert word in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('page', ['a4', 'letter', 'a3'])
def test_marker_too_big_for_page(tmp_path, capsys, page):
    rc, _, err = run(capsys, '--ids', '0', '--size-mm', 400, '--page', page, '--out', tmp_path / 'm.pdf')
    assert rc == 2 and len(err) == 1
    assert 'does not fit' in err[0] and page in err[0] and '--page fit' in err[0]
    assert list(tmp_path.iterdir()) == []


def test_bad_out_suffix_and_png_resolution(tmp_path, capsys):
    rc, _, err = run(capsys, '--ids', '0', '--size-mm', 50, '--out', tmp_path / 'm.svg')
    assert rc == 2 and len(err) == 1 and '.pdf or .png' in err[0]
    rc, _, err = run(capsys, '--ids', '0', '--size-mm', 5, '--dpi', 20, '--out', tmp_path / 'm.png')
    assert rc == 2 and len(err) == 1 and 'less than one pixel' in err[0]
    rc, _, err = run(capsys, '--ids', '0', '--size-mm', 2000, '--dpi', 600, '--out', tmp_path / 'm.png')
    assert rc == 2 and len(err) == 1 and 'lower --dpi' in err[0]
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_partial_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / 'm.pdf'
    out.write_bytes(b'the previous file')

    def broken(req, layout, path):
        path.write_bytes(b'%PDF-1.4 half a file')
        raise OSError(28, 'No space left on device', str(path))

    monkeypatch.setattr(M, 'write_pdf', broken)
    rc, lines, err = run(capsys, '--ids', '0-3', '--size-mm', 50, '--out', out)
    assert rc == 2 and lines == [] and len(err) == 1 and 'No space left on device' in err[0]
    assert out.read_bytes() == b'the previous file'                      # untouched
    assert [p.name for p in tmp_path.iterdir()] == ['m.pdf']            # and no temporary file
