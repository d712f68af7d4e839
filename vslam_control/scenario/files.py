"""Finding and reading scenario files: the package's config directories, data files beside a scenario, YAML read
with one-line errors, and parameter-file overlays (a calibration's output) laid over a scenario."""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from vslam_control.errors import ConfigError


def package_config_dirs() -> list[Path]:
    """Where the package's config/ lives: ament share (colcon), sys.prefix share (pip), the source tree (-e)."""
    dirs: list[Path] = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            dirs.append(Path(get_package_share_directory('vslam_control')) / 'config')
        except (PackageNotFoundError, ValueError, LookupError, OSError):  # OSError: AMENT_PREFIX_PATH unset
            pass
    except ImportError:
        pass
    dirs.append(Path(sys.prefix) / 'share' / 'vslam_control' / 'config')
    dirs.append(Path(__file__).resolve().parents[2] / 'config')     # the source tree's config/
    return dirs


def resolve_data_file(name: str | Path, base: Path | None = None) -> Path:
    """Find a config or robot file: as given, beside the scenario, then in the package's config dirs."""
    path = Path(name).expanduser()
    if path.is_absolute():
        return path
    candidates = ([Path.cwd() / path] + ([base / path] if base else [])
                  + [d / path for d in package_config_dirs()])
    for c in candidates:
        if c.is_file():
            return c
    return candidates[0]


def read_yaml(path: Path, param: str, what: str):
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark else ''
        raise ConfigError(param, f'{path}: invalid YAML{where}') from exc
    except OSError as exc:
        raise ConfigError(param, f'{path}: {exc.strerror}') from exc
    if raw is None:       # yaml.safe_load of an empty or all-comments file; running on the defaults would hide it
        raise ConfigError(param, f'{path}: the file is empty (or only comments): {what} needs at least '
                          'one node section')
    return raw



def apply_overlays(raw, overlays) -> dict:
    """``raw`` (a parsed scenario) with the keys of each overlay parameter file replacing its own, section by
    section, in order (a calibration's output: what a node's second ``--params-file`` does)."""
    for name in overlays:
        extra_path = Path(name).expanduser()
        if not extra_path.is_file():
            raise ConfigError('--overlay', f'no such parameter file: {extra_path}')
        extra = read_yaml(extra_path, '--overlay', 'an overlay')
        if not isinstance(raw, dict) or not isinstance(extra, dict):
            raise ConfigError('--overlay', f'{extra_path}: a parameter file must be a mapping of node sections')
        for section, body in extra.items():
            params = body.get('ros__parameters') if isinstance(body, dict) and set(body) == {'ros__parameters'} \
                else None
            if not isinstance(params, dict):
                raise ConfigError('--overlay', f'{extra_path}: section {section!r} must hold exactly one '
                                  'ros__parameters mapping')
            base = raw.setdefault(section, {'ros__parameters': {}})
            if not isinstance(base, dict):
                raise ConfigError(str(section), 'a section must hold exactly one ros__parameters mapping')
            base['ros__parameters'] = {**(base.get('ros__parameters') or {}), **params}
    return raw
