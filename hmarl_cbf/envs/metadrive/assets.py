"""MetaDrive's assets: use the real ones when present, else prepare the physics-only mode.

At its first engine start MetaDrive downloads ``assets.zip`` (render models, textures). The
physics (``use_render=False``, no camera observations) does not need them: MetaDrive only
checks that ``metadrive/assets/version.txt`` equals its version and that one grass texture
exists. :func:`prepare_assets` first tries MetaDrive's own download; when that fails (no
internet) it writes those two files and a marker, and :func:`asset_mode` then reports
``"physics-only"``. Run it with ``hmarl metadrive-setup``; ``make setup`` does.
"""

from __future__ import annotations

import importlib.util
import socket
from pathlib import Path

#: Written next to the placeholder files, so the mode is known later.
PHYSICS_ONLY_MARKER = "HMARL_PHYSICS_ONLY"
_GRASS = Path("textures", "grass1", "GroundGrassGreen002_COL_1K.jpg")
# a valid 1x1 grey JPEG (only its existence is checked; nothing is rendered from it)
_TINY_JPEG = bytes.fromhex(
    "ffd8ffe000104a46494600010100000100010000ffdb00430002010101010102010101020202020204030202020205040403040605060606"
    "05060606070908060709070606080b08090a0a0a0a0a06080b0c0b0a0c090a0a0affdb004301020202020202050303050a0706070a0a0a0a"
    "0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0a0affc00011080001000103"
    "012200021101031101ffc4001f0000010501010101010100000000000000000102030405060708090a0bffc400b510000201030302040305"
    "0504040000017d01020300041105122131410613516107227114328191a1082342b1c11552d1f02433627282090a161718191a2526272829"
    "2a3435363738393a434445464748494a535455565758595a636465666768696a737475767778797a838485868788898a9293949596979899"
    "9aa2a3a4a5a6a7a8a9aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5d6d7d8d9dae1e2e3e4e5e6e7e8e9eaf1f2f3f4f5f6f7f8f9"
    "faffc4001f0100030101010101010101010000000000000102030405060708090a0bffc400b5110002010204040304070504040001027700"
    "0102031104052131061241510761711322328108144291a1b1c109233352f0156272d10a162434e125f11718191a262728292a3536373839"
    "3a434445464748494a535455565758595a636465666768696a737475767778797a82838485868788898a92939495969798999aa2a3a4a5a6"
    "a7a8a9aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5d6d7d8d9dae2e3e4e5e6e7e8e9eaf2f3f4f5f6f7f8f9faffda000c030100"
    "02110311003f00f9fe8a28a00fffd9"
)


class MetaDriveMissingError(RuntimeError):
    """MetaDrive is not installed, or its assets are not prepared."""


def metadrive_dir() -> Path:
    """The installed ``metadrive`` package folder (without importing it)."""
    spec = importlib.util.find_spec("metadrive")
    if spec is None or not spec.submodule_search_locations:
        raise MetaDriveMissingError(
            "MetaDrive is not installed; install it with `pip install -e '.[metadrive]'` "
            "(metadrive-simulator==0.4.3), then run `hmarl metadrive-setup`")
    return Path(next(iter(spec.submodule_search_locations)))


def metadrive_version() -> str:
    from importlib.metadata import version

    return version("metadrive-simulator")


def asset_mode() -> str:
    """``"full"`` (MetaDrive's real assets), ``"physics-only"`` (prepared placeholders) or
    ``"missing"`` (MetaDrive would try to download at its first start)."""
    assets = metadrive_dir() / "assets"
    version_file = assets / "version.txt"
    if not version_file.exists() or not (assets / _GRASS).exists():
        return "missing"
    if version_file.read_text().strip() != metadrive_version():
        return "missing"
    return "physics-only" if (assets / PHYSICS_ONLY_MARKER).exists() else "full"


def require_assets() -> str:
    """Raise a clear error unless the assets are ready; returns the mode."""
    mode = asset_mode()
    if mode == "missing":
        raise MetaDriveMissingError(
            "MetaDrive's assets are not prepared; run `hmarl metadrive-setup` (downloads them, or prepares "
            "the physics-only mode when there is no internet)")
    return mode


def require_render_assets(what: str = "this rendering") -> None:
    """Raise a clear error when ``what`` needs MetaDrive's real assets but only the physics-only
    mode is prepared (the top-down renderer needs none and does not call this)."""
    if asset_mode() != "full":
        raise MetaDriveMissingError(
            f"{what} needs MetaDrive's real assets, but only the physics-only mode is prepared; "
            "run `hmarl metadrive-setup` with internet access to download them, or use the top-down renderer")


def _download(timeout_s: float) -> None:
    from metadrive.pull_asset import pull_asset

    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout_s)
    try:
        pull_asset(update=True)
    finally:
        socket.setdefaulttimeout(old)


def _write_physics_only(assets: Path) -> None:
    (assets / _GRASS).parent.mkdir(parents=True, exist_ok=True)
    if not (assets / _GRASS).exists():
        (assets / _GRASS).write_bytes(_TINY_JPEG)
    (assets / "version.txt").write_text(metadrive_version() + "\n")
    (assets / PHYSICS_ONLY_MARKER).write_text(
        "Prepared by `hmarl metadrive-setup`: placeholders for MetaDrive's asset checks only. Physics and the\n"
        "top-down renderer work; 3D rendering needs the real assets (`hmarl metadrive-setup` with internet access).\n")


def prepare_assets(download: bool = True, timeout_s: float = 20.0, log=print) -> str:
    """Make MetaDrive startable; returns the active mode (``"full"`` or ``"physics-only"``).

    Keeps real assets that are already there. Otherwise, with ``download``, tries MetaDrive's
    own download first (``timeout_s`` per network operation); if it fails or ``download`` is
    false, prepares the physics-only mode.
    """
    assets = metadrive_dir() / "assets"
    mode = asset_mode()
    if mode == "full":
        log(f"MetaDrive {metadrive_version()}: real assets present ({assets}); mode: full")
        return mode
    if download:
        try:
            if (assets / PHYSICS_ONLY_MARKER).exists():  # let the download replace the placeholders
                (assets / "version.txt").unlink(missing_ok=True)
            _download(timeout_s)
            (assets / PHYSICS_ONLY_MARKER).unlink(missing_ok=True)
            if asset_mode() == "full":
                log(f"MetaDrive {metadrive_version()}: downloaded the real assets; mode: full")
                return "full"
        except Exception as err:  # noqa: BLE001 - any download failure falls back to physics-only
            log(f"MetaDrive assets could not be downloaded ({type(err).__name__}: {str(err)[:120]})")
    _write_physics_only(assets)
    log(f"MetaDrive {metadrive_version()}: prepared the PHYSICS-ONLY mode in {assets} "
        "(simulation and top-down rendering work; 3D rendering does not); mode: physics-only")
    return "physics-only"
