"""What every command-line tool shares: the error convention and the output folder."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

from ..errors import ConfigError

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
