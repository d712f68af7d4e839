"""What every command-line tool shares: the error convention and the output folder."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

from vslam_control.errors import ConfigError

EXIT_CONFIG = 2


def run_tool(name: str, body: Callable[[], int]) -> int:
    """Run ``body``; a ConfigError or bad path becomes ``name: error: <one line>`` and exit code 2."""
    try:
        return body()
    except ConfigError as exc:
        print(f'{name}: error: {exc}', file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        print(f'{name}: interrupted', file=sys.stderr)
        return 130


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON through a temporary file so a crash never leaves a truncated file behind."""
    tmp = path.with_suffix(path.suffix + '.tmp')
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False, allow_nan=False) + '\n')
    tmp.replace(path)


def prepare_out_dir(name: str, out: str) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError('--out', f'{path} exists and is not a directory')
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError('--out', f'cannot create {path}: {exc.strerror}') from None
    return path


def write_run_outputs(out: Path, log, metrics: dict, figures: bool, warnings: list[str]) -> None:
    """What vslam_sim and vslam_replay both leave in --out: log.npz, metrics.json, figures, and the table."""
    from vslam_control.recording.metrics import format_table, save_log

    save_log(log, out / 'log.npz')
    write_json_atomic(out / 'metrics.json', metrics)
    if figures:
        from vslam_control.recording.plots import make_figures
        make_figures(log, out)
    print(format_table(metrics))
    for warning in warnings:
        print(f'warning: {warning}', file=sys.stderr)
    print(f'wrote {out}/metrics.json')
