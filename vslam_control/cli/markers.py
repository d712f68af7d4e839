"""``vslam_markers``: printable fiducial markers at their true physical size.

    vslam_markers --ids 0-19,100-103 --size-mm 300 --out markers.pdf --page a3
    vslam_markers --ids 7 --size-mm 200 --dpi 600 --out marker.png        # marker_7.png
    vslam_markers --ids 0-3 --size-mm 100 --out printed/                  # printed/marker_<family>_<id>.png
    vslam_markers --board 6x8 --size-mm 40 --gap-mm 10 --out board.pdf   # a calibration board (vslam_calibrate)

The size is the outer side of the black square, as in ``marker_size_m``; every marker also gets its white quiet
zone of one cell, which the detector needs. PDF: vector drawing (exact at any printer resolution), as many markers
per page as fit inside 10 mm margins, a caption under each marker and a scale bar on each page to check that the
printer did not scale; ``--page fit`` gives one marker per page, the page sized to it. PNG: one file per id, the
pattern scaled by a whole number of pixels per cell so that the black square has the size at ``--dpi``, which is
written into the file. Print at 100 % ("actual size"), then measure the printed black square.

``--board ROWSxCOLS``: one calibration board instead (calibration/board.py): rows x cols markers, black squares
``--size-mm`` wide and ``--gap-mm`` apart, ids from ``--first-id`` (default 200) row by row. PDF: one page (the
board centred on --page, or ``fit``), the caption (rows, cols, family, ids, sizes) under it and the scale bar. PNG:
one image, markers placed at their pitch in pixels at ``--dpi`` (a whole number of pixels per cell; each position
rounded to the nearest pixel).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from vslam_control.cli.common import prepare_out_dir, run_tool
from vslam_control.errors import ConfigError
from vslam_control.perception.markers import FAMILIES, cells, family_size, marker_pattern

PROG = 'vslam_markers'
MM_PER_INCH = 25.4
PT_PER_INCH = 72.0

#: portrait page sizes, width × height [mm]
PAGES_MM: dict[str, tuple[float, float]] = {'a4': (210.0, 297.0), 'a3': (297.0, 420.0), 'letter': (215.9, 279.4)}
PAGE_CHOICES = (*PAGES_MM, 'fit')
MARGIN_MM = 10.0            # unprinted border of every page
GAP_MM = 5.0                # between neighbouring markers (outside their quiet zones)
CAPTION_PT = 8.0            # caption font size
CAPTION_GAP_MM = 1.5        # quiet zone → caption
CAPTION_LINE_MM = CAPTION_PT * 1.25 / PT_PER_INCH * MM_PER_INCH
SCALE_LENGTHS_MM = (100.0, 50.0, 20.0, 10.0)   # the longest that fits is drawn
SCALE_TICK_MM = 10.0
SCALE_BAR_H_MM = 0.8
SCALE_TICK_H_MM = 2.0
SCALE_TICK_W_MM = 0.2
SCALE_LABEL_GAP_MM = 3.0
SCALE_STRIP_MM = 6.0        # height reserved for the scale bar at the bottom of the page
STRIP_GAP_MM = 5.0          # markers → scale bar
MAX_PAGE_MM = 200 * MM_PER_INCH        # the largest page a PDF can describe (14400 pt)
MAX_PNG_SIDE_PX = 20000
MAX_DPI = 10000
SIZE_TOLERANCE = 0.005      # report the PNG's actual size when it differs more than this from the request


@dataclass(frozen=True)
class Request:
    """The validated command line."""

    family: str
    ids: tuple[int, ...]
    size_mm: float
    dpi: int
    page: str
    out: Path
    kind: str               # 'pdf', 'png' (one file per id beside --out) or 'dir'


@dataclass(frozen=True)
class Layout:
    """Where the markers go on a page [mm, origin bottom-left]."""

    page_w: float
    page_h: float
    cols: int
    rows: int
    tile_w: float           # the wider of the quiet-zone square and the caption
    tile_h: float           # quiet-zone square + caption
    wrap: bool              # the caption on two lines
    x0: float               # left edge of the first column
    scale_mm: float         # length of the scale bar

    @property
    def per_page(self) -> int:
        return self.cols * self.rows

    def slot(self, k: int) -> tuple[float, float]:
        """Top-left corner of the k-th tile on the page."""
        r, c = divmod(k, self.cols)
        return self.x0 + c * (self.tile_w + GAP_MM), self.page_h - MARGIN_MM - r * (self.tile_h + GAP_MM)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--ids', metavar='LIST', help='comma-separated ids and inclusive ranges, e.g. 0-19,100-103')
    ap.add_argument('--board', metavar='ROWSxCOLS', help='a calibration board of rows x cols markers instead of '
                    '--ids (with --gap-mm, --first-id)')
    ap.add_argument('--gap-mm', metavar='MM', help='--board: gap between neighbouring black squares [mm]')
    ap.add_argument('--first-id', default='200', metavar='N', help='--board: id of the top-left marker, ids run '
                    'row by row (default: %(default)s)')
    ap.add_argument('--size-mm', required=True, metavar='MM', help='side of the black square [mm]')
    ap.add_argument('--out', required=True,
                    help='FILE.pdf (all markers), FILE.png (FILE_<id>.png per id) or a directory '
                         '(DIR/marker_<family>_<id>.png)')
    ap.add_argument('--family', default='apriltag_36h11', help=f'marker family: {", ".join(FAMILIES)} '
                    '(default: %(default)s)')
    ap.add_argument('--page', default='a4', metavar='|'.join(PAGE_CHOICES),
                    help='PDF page size; fit: one marker per page, the page sized to it (default: %(default)s)')
    ap.add_argument('--dpi', default='600', help='PNG resolution [dots per inch]; the PDF is vector '
                    '(default: %(default)s)')
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    if (args.ids is None) == (args.board is None):
        raise ConfigError('--ids', 'give either --ids LIST (markers) or --board ROWSxCOLS (a calibration board)')
    if args.board is not None:
        return _run_board(args)
    if args.gap_mm is not None:
        raise ConfigError('--gap-mm', 'is an option of --board')
    req = validate(args)                  # everything is checked before anything is written
    if req.kind == 'pdf':
        layout = pdf_layout(req)
        _write_atomic([req.out], lambda tmps: write_pdf(req, layout, tmps[0]))
        n, pages = len(req.ids), math.ceil(len(req.ids) / layout.per_page)
        print(f'wrote {req.out}: {n} marker{"s" * (n != 1)} on {pages} page{"s" * (pages != 1)} '
              f'({req.page}, black square {fmt_mm(req.size_mm)} mm)')
        return 0
    ppc, actual_mm = png_scale(req)
    paths = png_paths(req)
    if req.kind == 'dir':
        prepare_out_dir(PROG, str(req.out))
    _write_atomic(paths, lambda tmps: write_pngs(req, ppc, tmps))
    if abs(actual_mm - req.size_mm) > SIZE_TOLERANCE * req.size_mm:
        print(f'warning: at {req.dpi} dpi the black square is {actual_mm:.2f} mm, not {fmt_mm(req.size_mm)} mm '
              f'({ppc} px per cell, a whole number); choose another --dpi for a closer size', file=sys.stderr)
    for path in paths:
        print(f'wrote {path}: 1 marker, {ppc * (cells(req.family) + 2)} px square at {req.dpi} dpi '
              f'(black square {actual_mm:.2f} mm)')
    return 0


# ---------------------------------------------------------------------------------------------- validation

def _dpi_and_page(args: argparse.Namespace) -> tuple[int, str]:
    dpi = parse_int('--dpi', args.dpi)
    if not 0 < dpi <= MAX_DPI:
        raise ConfigError('--dpi', f'must be between 1 and {MAX_DPI} (got {dpi})')
    page = args.page.lower()
    if page not in PAGE_CHOICES:
        raise ConfigError('--page', f"unknown page size '{args.page}' (known: {', '.join(PAGE_CHOICES)})")
    return dpi, page


def validate(args: argparse.Namespace) -> Request:
    family = args.family
    if family not in FAMILIES:
        raise ConfigError('--family', f"unknown marker family '{family}' (known: {', '.join(FAMILIES)})")
    ids = parse_ids(args.ids, family)
    size_mm = parse_float('--size-mm', args.size_mm)
    if not size_mm > 0.0:
        raise ConfigError('--size-mm', f'must be positive (got {args.size_mm})')
    dpi, page = _dpi_and_page(args)
    out, kind = _output_kind(args.out)
    req = Request(family, ids, size_mm, dpi, page, out, kind)
    if kind == 'pdf':
        pdf_layout(req)                   # raises if the marker does not fit on the page
    else:
        png_scale(req)                    # raises if the resolution is too low or the image too large
    return req


def parse_ids(text: str, family: str) -> tuple[int, ...]:
    """``'0-19,100-103'`` → ids, in the given order; every id within the family, none twice."""
    n = family_size(family)
    if not text.strip():
        raise ConfigError('--ids', 'no ids given')
    ids: list[int] = []
    for item in (t.strip() for t in text.split(',')):
        m = re.fullmatch(r'([0-9]+)(?:\s*-\s*([0-9]+))?', item)
        if m is None:
            what = 'an empty item' if not item else f"'{item}'"
            raise ConfigError('--ids', f"{what} in '{text}' is neither an id nor a range a-b (ids are integers "
                              f'0..{n - 1} in {family})')
        a = int(m[1])
        b = int(m[2]) if m[2] is not None else a
        if b < a:
            raise ConfigError('--ids', f"range '{item}' is empty (its start is larger than its end)")
        if b >= n:
            which = f'id {b}' if m[2] is None else f"range '{item}'"
            raise ConfigError('--ids', f'{which} is outside {family}, which has ids 0..{n - 1}')
        ids.extend(range(a, b + 1))
    repeated = sorted(i for i, k in Counter(ids).items() if k > 1)
    if repeated:
        shown = ', '.join(map(str, repeated[:10])) + (', ...' if len(repeated) > 10 else '')
        raise ConfigError('--ids', f'id{"s" * (len(repeated) > 1)} {shown} given more than once')
    return tuple(ids)


def parse_float(param: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(param, f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise ConfigError(param, f"'{text}' is not a finite number")
    return value


def parse_int(param: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(param, f"'{text}' is not an integer") from None


def _output_kind(text: str) -> tuple[Path, str]:
    out = Path(text)
    suffix = '' if text.endswith(('/', os.sep)) else out.suffix.lower()      # 'x.png/' is a directory
    if suffix in ('.pdf', '.png'):
        if out.is_dir():
            raise ConfigError('--out', f'{out} is a directory')
        return out, suffix[1:]
    if out.is_dir() or not suffix:
        if out.exists() and not out.is_dir():
            raise ConfigError('--out', f'{out} exists and is not a directory')
        return out, 'dir'
    raise ConfigError('--out', f"'{text}' must end in .pdf or .png, or be a directory")


# ---------------------------------------------------------------------------------------------- PDF

def fmt_mm(x: float) -> str:
    return f'{x:.1f}' if abs(10.0 * x - round(10.0 * x)) < 1e-9 else f'{x:.6g}'


def caption(family: str, marker_id: int, size_mm: float, wrap: bool = False) -> str:
    """``apriltag_36h11 id 7 - black square 200.0 mm``; on two lines with ``wrap`` (markers narrower than it)."""
    sep = '\n' if wrap else ' - '
    return f'{family} id {marker_id}{sep}black square {fmt_mm(size_mm)} mm'


def scale_label(length_mm: float) -> str:
    return f'{length_mm:g} mm - print at 100 % (actual size)'


def text_width_mm(text: str, size_pt: float = CAPTION_PT) -> float:
    """Width of ``text`` (its widest line) in the default font, as the PDF draws it."""
    from matplotlib.textpath import TextPath

    return max(TextPath((0.0, 0.0), line, size=size_pt).get_extents().width
               for line in text.split('\n')) / PT_PER_INCH * MM_PER_INCH


def quiet_side_mm(req: Request) -> float:
    """Side of the marker with its quiet zone (one cell on every side)."""
    n = cells(req.family)
    return req.size_mm * (n + 2) / n


def pdf_layout(req: Request) -> Layout:
    q = quiet_side_mm(req)
    longest = max(req.ids, key=lambda i: len(str(i)))
    wrap = text_width_mm(caption(req.family, longest, req.size_mm)) > q
    tile_w = max(q, text_width_mm(caption(req.family, longest, req.size_mm, wrap)))
    tile_h = q + CAPTION_GAP_MM + (1 + wrap) * CAPTION_LINE_MM
    bottom = SCALE_STRIP_MM + STRIP_GAP_MM            # reserved under the markers for the scale bar

    def scale_fits(avail_w: float) -> float | None:
        return next((L for L in SCALE_LENGTHS_MM
                     if L + SCALE_LABEL_GAP_MM + text_width_mm(scale_label(L)) <= avail_w + 1e-9), None)

    if req.page == 'fit':
        min_w = SCALE_LENGTHS_MM[-1] + SCALE_LABEL_GAP_MM + text_width_mm(scale_label(SCALE_LENGTHS_MM[-1]))
        avail_w = max(tile_w, min_w)
        page_w, page_h = avail_w + 2 * MARGIN_MM, tile_h + bottom + 2 * MARGIN_MM
        if max(page_w, page_h) > MAX_PAGE_MM:
            raise ConfigError('--size-mm', f'a {fmt_mm(req.size_mm)} mm marker needs a {page_w:.0f} x '
                              f'{page_h:.0f} mm page, larger than a PDF page can be ({MAX_PAGE_MM:.0f} mm)')
        return Layout(page_w, page_h, 1, 1, tile_w, tile_h, wrap, MARGIN_MM + (avail_w - tile_w) / 2,
                      scale_fits(avail_w))
    page_w, page_h = PAGES_MM[req.page]
    avail_w, avail_h = page_w - 2 * MARGIN_MM, page_h - 2 * MARGIN_MM - bottom
    cols = math.floor((avail_w + GAP_MM) / (tile_w + GAP_MM) + 1e-9)
    rows = math.floor((avail_h + GAP_MM) / (tile_h + GAP_MM) + 1e-9)
    if cols < 1 or rows < 1:
        raise ConfigError('--size-mm', f'a {fmt_mm(req.size_mm)} mm marker ({tile_w:.1f} x {tile_h:.1f} mm with '
                          f'its quiet zone and caption) does not fit on {req.page} ({avail_w:.0f} x '
                          f'{avail_h:.0f} mm inside the margins and scale bar); use --page fit or a larger page')
    used_w = cols * tile_w + (cols - 1) * GAP_MM
    return Layout(page_w, page_h, cols, rows, tile_w, tile_h, wrap, MARGIN_MM + (avail_w - used_w) / 2,
                  scale_fits(avail_w))


def black_cells_path(family: str, marker_id: int, left: float, top: float, cell: float):
    """The black cells of the marker (no quiet zone) as one compound path, one rectangle per run of black cells in
    a row, all counter-clockwise: one fill, so no seams between neighbouring cells."""
    import numpy as np
    from matplotlib.path import Path as MplPath

    black = marker_pattern(family, marker_id, 1, quiet_zone=False) < 128
    verts, codes = [], []
    for r, row in enumerate(black):
        edges = np.flatnonzero(np.diff(np.concatenate(([0], row.astype(np.int8), [0]))))
        for c0, c1 in zip(edges[0::2], edges[1::2]):
            x0, x1 = left + c0 * cell, left + c1 * cell
            y1, y0 = top - r * cell, top - (r + 1) * cell
            verts += [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
            codes += [MplPath.MOVETO, MplPath.LINETO, MplPath.LINETO, MplPath.LINETO, MplPath.CLOSEPOLY]
    return MplPath(verts, codes)


def page_figures(req: Request, layout: Layout):
    """One matplotlib Figure per page, sized to the page; drawing units are millimetres."""
    from matplotlib.figure import Figure

    n = cells(req.family)
    cell = req.size_mm / n
    q = quiet_side_mm(req)
    for start in range(0, len(req.ids), layout.per_page):
        fig = Figure(figsize=(layout.page_w / MM_PER_INCH, layout.page_h / MM_PER_INCH), facecolor='white')
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))     # the whole page, in mm
        ax.set_xlim(0.0, layout.page_w)
        ax.set_ylim(0.0, layout.page_h)
        ax.set_axis_off()
        for k, marker_id in enumerate(req.ids[start:start + layout.per_page]):
            tx, ty = layout.slot(k)
            left, top = tx + (layout.tile_w - q) / 2 + cell, ty - cell      # the black square's top-left corner
            _fill(ax, black_cells_path(req.family, marker_id, left, top, cell))
            ax.text(tx + layout.tile_w / 2, ty - q - CAPTION_GAP_MM,
                    caption(req.family, marker_id, req.size_mm, layout.wrap),
                    ha='center', va='top', ma='center', fontsize=CAPTION_PT)
        _scale_bar(ax, MARGIN_MM, MARGIN_MM, layout.scale_mm)
        yield fig


def _fill(ax, path) -> None:
    from matplotlib.patches import PathPatch

    ax.add_patch(PathPatch(path, facecolor='black', edgecolor='none', linewidth=0.0, snap=False))


def _scale_bar(ax, x: float, y: float, length: float) -> None:
    """A bar ``length`` mm long from (x, y), ticks every 10 mm, and the label."""
    from matplotlib.path import Path as MplPath

    def rect(x0: float, w: float, h: float) -> MplPath:
        return MplPath([(x0, y), (x0 + w, y), (x0 + w, y + h), (x0, y + h), (x0, y)], closed=True)

    ticks = [rect(x + t * SCALE_TICK_MM - SCALE_TICK_W_MM / 2, SCALE_TICK_W_MM, SCALE_TICK_H_MM)
             for t in range(int(round(length / SCALE_TICK_MM)) + 1)]
    _fill(ax, MplPath.make_compound_path(rect(x, length, SCALE_BAR_H_MM), *ticks))
    ax.text(x + length + SCALE_LABEL_GAP_MM, y, scale_label(length), ha='left', va='bottom', fontsize=CAPTION_PT)


def write_pdf(req: Request, layout: Layout, path: Path) -> None:
    from matplotlib.backends.backend_pdf import PdfPages

    title = f'{req.family} markers, black square {fmt_mm(req.size_mm)} mm'
    with PdfPages(path, metadata={'Title': title, 'Creator': PROG}) as pdf:
        for fig in page_figures(req, layout):
            pdf.savefig(fig)


# ---------------------------------------------------------------------------------------------- PNG

def png_scale(req: Request) -> tuple[int, float]:
    """Whole pixels per cell closest to the requested size at ``--dpi``, and the resulting black square [mm]."""
    n = cells(req.family)
    square_px = req.size_mm / MM_PER_INCH * req.dpi
    ppc = round(square_px / n)
    if ppc < 1:
        raise ConfigError('--dpi', f'at {req.dpi} dpi a {fmt_mm(req.size_mm)} mm black square is {square_px:.1f} '
                          f'px, less than one pixel for each of its {n} cells; raise --dpi')
    side = ppc * (n + 2)
    if side > MAX_PNG_SIDE_PX:
        raise ConfigError('--dpi', f'the image would be {side} x {side} px (more than {MAX_PNG_SIDE_PX}); lower '
                          '--dpi or write a PDF')
    return ppc, ppc * n / req.dpi * MM_PER_INCH


def png_paths(req: Request) -> list[Path]:
    if req.kind == 'dir':
        return [req.out / f'marker_{req.family}_{i}.png' for i in req.ids]
    return [req.out.with_name(f'{req.out.stem}_{i}.png') for i in req.ids]


def write_pngs(req: Request, ppc: int, paths: list[Path]) -> None:
    from PIL import Image  # a dependency of matplotlib

    for marker_id, path in zip(req.ids, paths):
        img = marker_pattern(req.family, marker_id, ppc)
        Image.fromarray(img).save(path, format='PNG', dpi=(req.dpi, req.dpi))


# ---------------------------------------------------------------------------------------------- board

def board_caption(board) -> str:
    return (f'{board.rows} x {board.cols} board (rows x cols), {board.family} ids {board.first_id}-{board.ids[-1]} '
            f'row by row - black square {fmt_mm(board.marker_m * 1e3)} mm, gap {fmt_mm(board.gap_m * 1e3)} mm')


def _run_board(args: argparse.Namespace) -> int:
    from vslam_control.calibration.board import MarkerBoard, parse_grid

    if args.gap_mm is None:
        raise ConfigError('--gap-mm', 'a board needs the gap between its black squares')
    rows, cols = parse_grid(args.board)
    size_mm, gap_mm = parse_float('--size-mm', args.size_mm), parse_float('--gap-mm', args.gap_mm)
    if not size_mm > 0.0:
        raise ConfigError('--size-mm', f'must be positive (got {args.size_mm})')
    board = MarkerBoard(rows, cols, size_mm * 1e-3, gap_mm * 1e-3, parse_int('--first-id', args.first_id),
                        args.family)
    dpi, page = _dpi_and_page(args)
    out, kind = _output_kind(args.out)
    if kind == 'dir':
        raise ConfigError('--out', f"a board is one file: '{args.out}' must end in .pdf or .png")
    req = Request(board.family, tuple(int(i) for i in board.ids), size_mm, dpi, page, out, kind)
    if kind == 'pdf':
        geometry = board_page(req, board)
        _write_atomic([out], lambda tmps: write_board_pdf(req, board, geometry, tmps[0]))
        print(f'wrote {out}: {board_caption(board)} ({page}, {geometry[0]:.0f} x {geometry[1]:.0f} mm page)')
        return 0
    ppc, actual_mm = png_scale(req)
    image = board_image(board, ppc, dpi)
    if max(image.shape) > MAX_PNG_SIDE_PX:
        raise ConfigError('--dpi', f'the image would be {image.shape[1]} x {image.shape[0]} px (more than '
                          f'{MAX_PNG_SIDE_PX}); lower --dpi or write a PDF')

    def write(tmps: list[Path]) -> None:
        from PIL import Image  # a dependency of matplotlib

        Image.fromarray(image).save(tmps[0], format='PNG', dpi=(dpi, dpi))
    _write_atomic([out], write)
    print(f'wrote {out}: {board_caption(board)}, {image.shape[1]} x {image.shape[0]} px at {dpi} dpi (black square '
          f'{actual_mm:.2f} mm)')
    return 0


def board_extent_mm(board) -> tuple[float, float, float]:
    """(width, height) of the board with its outer quiet zone, and the cell [mm]."""
    cell = board.marker_m * 1e3 / cells(board.family)
    w, h = board.size_m
    return w * 1e3 + 2 * cell, h * 1e3 + 2 * cell, cell


def board_page(req: Request, board) -> tuple[float, float, float, float]:
    """(page width, page height, scale bar length, left edge of the board) [mm]; ConfigError if it does not fit."""
    bw, bh, _ = board_extent_mm(board)
    text_w = text_width_mm(board_caption(board))
    scale_w = [L for L in SCALE_LENGTHS_MM if L + SCALE_LABEL_GAP_MM + text_width_mm(scale_label(L))
               <= max(bw, text_w) + 1e-9] or [SCALE_LENGTHS_MM[-1]]
    need_w = max(bw, text_w, scale_w[0] + SCALE_LABEL_GAP_MM + text_width_mm(scale_label(scale_w[0])))
    need_h = bh + CAPTION_GAP_MM + CAPTION_LINE_MM + STRIP_GAP_MM + SCALE_STRIP_MM
    if req.page == 'fit':
        page_w, page_h = need_w + 2 * MARGIN_MM, need_h + 2 * MARGIN_MM
        if max(page_w, page_h) > MAX_PAGE_MM:
            raise ConfigError('--size-mm', f'the board needs a {page_w:.0f} x {page_h:.0f} mm page, larger than a '
                              f'PDF page can be ({MAX_PAGE_MM:.0f} mm)')
    else:
        page_w, page_h = PAGES_MM[req.page]
        if need_w > page_w - 2 * MARGIN_MM + 1e-9 or need_h > page_h - 2 * MARGIN_MM + 1e-9:
            raise ConfigError('--size-mm', f'the board ({bw:.1f} x {bh:.1f} mm with its quiet zone, caption and '
                              f'scale bar) does not fit on {req.page}; use --page fit or a larger page')
    avail_w = page_w - 2 * MARGIN_MM
    scale = next(L for L in SCALE_LENGTHS_MM + (SCALE_LENGTHS_MM[-1],)
                 if L + SCALE_LABEL_GAP_MM + text_width_mm(scale_label(L)) <= avail_w + 1e-9)
    return page_w, page_h, scale, MARGIN_MM + (avail_w - bw) / 2


def write_board_pdf(req: Request, board, geometry, path: Path) -> None:
    """The board on one page: its black cells (vector), the caption under it, the scale bar."""
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    page_w, page_h, scale, x0 = geometry
    bw, bh, cell = board_extent_mm(board)
    pitch = board.pitch_m * 1e3
    fig = Figure(figsize=(page_w / MM_PER_INCH, page_h / MM_PER_INCH), facecolor='white')
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0.0, page_w)
    ax.set_ylim(0.0, page_h)
    ax.set_axis_off()
    top = page_h - MARGIN_MM
    for k, marker_id in enumerate(board.ids):
        r, c = divmod(k, board.cols)
        _fill(ax, black_cells_path(board.family, int(marker_id), x0 + cell + c * pitch, top - cell - r * pitch,
                                   cell))
    ax.text(page_w / 2, top - bh - CAPTION_GAP_MM, board_caption(board), ha='center', va='top', fontsize=CAPTION_PT)
    _scale_bar(ax, MARGIN_MM, MARGIN_MM, scale)
    with PdfPages(path, metadata={'Title': board_caption(board), 'Creator': PROG}) as pdf:
        pdf.savefig(fig)


def board_image(board, ppc: int, dpi: int):
    """The board as a uint8 image at ``dpi``: each black square ``ppc`` pixels per cell, at its pitch."""
    import numpy as np

    n = cells(board.family)
    px_per_mm = dpi / MM_PER_INCH
    pitch = board.pitch_m * 1e3 * px_per_mm
    side = ppc * n
    w = round((board.cols - 1) * pitch) + side + 2 * ppc
    h = round((board.rows - 1) * pitch) + side + 2 * ppc
    img = np.full((h, w), 255, dtype=np.uint8)
    for k, marker_id in enumerate(board.ids):
        r, c = divmod(k, board.cols)
        x, y = ppc + round(c * pitch), ppc + round(r * pitch)
        img[y:y + side, x:x + side] = marker_pattern(board.family, int(marker_id), ppc, quiet_zone=False)
    return img


# ---------------------------------------------------------------------------------------------- output

def _write_atomic(paths: list[Path], write) -> None:
    """``write(temporary paths)``, then rename each onto its final path; on any failure no output is left."""
    tmps = [p.with_name(f'.{p.name}.{os.getpid()}.tmp') for p in paths]
    try:
        for d in {p.parent for p in paths}:
            d.mkdir(parents=True, exist_ok=True)
        write(tmps)
        for tmp, path in zip(tmps, paths):
            tmp.replace(path)
    except OSError as exc:
        raise ConfigError('--out', f'cannot write {exc.filename or paths[0]}: {exc.strerror or exc}') from None
    finally:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)


if __name__ == '__main__':
    sys.exit(main())
