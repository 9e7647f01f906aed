"""Finding CARLA maps and Leaderboard routes: explicit path, data directory, or user cache.

Order: an explicit path; `<data_dir>/maps/<Town>.xodr` where data_dir comes from the argument
or `D2BC_DATA_DIR` (tests and CI point it at the repository's `../shared`); then the user
cache (`~/.cache/d2bc`, or `$D2BC_CACHE_DIR`), filled on first use by downloading from the
public source and checking the sha256. The files are never copied into the repository.
"""

from __future__ import annotations

import hashlib
import os
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from d2bc.errors import D2BCError
from d2bc.files import atomic_path


@dataclass(frozen=True)
class Asset:
    relative_path: str  # inside a data directory
    sha256: str | None
    url: str


_SCENIC = "https://raw.githubusercontent.com/BerkeleyLearnVerify/Scenic/7529c3e3/assets/maps/CARLA"
_LEADERBOARD = "https://raw.githubusercontent.com/carla-simulator/leaderboard/2165f5e4/data"

ASSETS = {
    "Town01": Asset(
        "maps/Town01.xodr",
        "97a7f6ac67812567e5c8ee0599cd823b23f80f30f3f97c502212e38b72e2b709",
        f"{_SCENIC}/Town01.xodr",
    ),
    "Town02": Asset(
        "maps/Town02.xodr",
        "953c05f17def231239ffcadba3307628a82d0d335b67b4e29c3098f7aed1dd7d",
        f"{_SCENIC}/Town02.xodr",
    ),
    # Pinned to the copies the project ships beside the repository (shared/routes); a download
    # that differs from them is refused rather than silently giving other routes.
    "routes_training": Asset(
        "routes/leaderboard1_routes_training.xml",
        "c0fea5c0af6057aa2c8576eaa90ccc87766ac858b0789666403a6fed7bb1af7d",
        f"{_LEADERBOARD}/routes_training.xml",
    ),
    "routes_testing": Asset(
        "routes/leaderboard1_routes_testing.xml",
        "1426c948de84cd58bfbeb812be7fe7ec0af46ac1d751c894d7cef91cf38e8ee4",
        f"{_LEADERBOARD}/routes_testing.xml",
    ),
}


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check(path: Path, asset: Asset) -> Path:
    if asset.sha256 is not None and (actual := sha256_of(path)) != asset.sha256:
        raise D2BCError(
            f"{path}: sha256 {actual} does not match the expected {asset.sha256}; "
            "the file is damaged or a different version: replace it"
        )
    return path


def cache_dir() -> Path:
    return Path(os.environ.get("D2BC_CACHE_DIR", Path.home() / ".cache" / "d2bc"))


def resolve_asset(
    name: str,
    explicit: str | Path | None = None,
    data_dir: str | Path | None = None,
    download: bool = True,
) -> Path:
    """The local path of asset `name` (e.g. "Town01"), verified by sha256 where one is known."""
    if name not in ASSETS:
        raise D2BCError(f"unknown asset {name!r}: expected one of {sorted(ASSETS)}")
    asset = ASSETS[name]
    if explicit is not None:
        path = Path(explicit)
        if not path.is_file():
            raise D2BCError(f"{path}: no such file (given explicitly for {name})")
        return _check(path, asset)
    searched = []
    for root in (data_dir, os.environ.get("D2BC_DATA_DIR"), cache_dir()):
        if root is None:
            continue
        path = Path(root) / asset.relative_path
        searched.append(str(path))
        if path.is_file():
            return _check(path, asset)
    target = cache_dir() / asset.relative_path
    if download:
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(target) as tmp:
                with urllib.request.urlopen(asset.url, timeout=30) as response:
                    tmp.write_bytes(response.read())
                _check(tmp, asset)  # a mismatch leaves nothing behind
            return target
        except OSError as exc:
            searched.append(f"download from {asset.url} failed ({exc})")
    raise D2BCError(
        f"{name} not found. Looked at: {'; '.join(searched) or '(nothing)'}. Put the file at "
        f"<data dir>/{asset.relative_path} and set D2BC_DATA_DIR, or place it at {target}"
    )
