"""Random wall re-texturing of an existing Doom/Hexen/UDMF map.

SPTM trained on its maze with many random wall-texture variants (and SFL/SGM evaluated on
MAP05 of that 400-map copy, which is not available here; see ``shared/maps/README.md``).
:func:`retexture_wad` rebuilds such variants from the single base map: it copies the map's
lumps unchanged (vertices, linedefs, sectors, things, BSP nodes, blockmap, ACS ``BEHAVIOR``)
and rewrites only the wall textures of each sidedef with textures drawn from the freedoom2
IWAD, one independent draw per variant, deterministic in ``seed``. Geometry is untouched, so a
random policy's success rates and all :class:`~torchrl_sfl.envs.geometry.MapGeometry` distances
are the same on every variant.

Example:
    >>> import tempfile, pathlib
    >>> from torchrl_sfl.envs.mazes import generate_maze
    >>> tmp = pathlib.Path(tempfile.mkdtemp())
    >>> src = generate_maze(3, 3, seed=0, objects=False).write_wad(tmp / "base.wad")
    >>> out = retexture_wad(src, tmp / "retex.wad", seed=7, n_variants=3)
    >>> from torchrl_sfl.envs.wad import wad_map_names
    >>> wad_map_names(out)
    ['MAP01', 'MAP02', 'MAP03']
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from torchrl_sfl.envs.wad import _MAP_LUMPS, read_wad, write_wad
from torchrl_sfl.envs.mazes import _check_textures

__all__ = ["retexture_wad"]

_SIDEDEF_BLOCK = re.compile(r"(sidedef\s*\{)([^}]*)(\})", re.I)
_TEX_FIELD = re.compile(r'(texture(?:top|bottom|middle)\s*=\s*")([^"]*)(")', re.I)


def _map_lump_span(lumps: list[tuple[str, bytes]], map_name: str) -> tuple[int, int]:
    """Index range ``[start, end)`` of the map marker and its lumps."""
    key = map_name.upper()
    for i, (name, _) in enumerate(lumps):
        if name == key and i + 1 < len(lumps) and lumps[i + 1][0] in ("THINGS", "TEXTMAP"):
            j = i + 1
            seen: set[str] = set()
            udmf = lumps[i + 1][0] == "TEXTMAP"
            while j < len(lumps) and lumps[j][0] in _MAP_LUMPS and (udmf or lumps[j][0] not in seen):
                seen.add(lumps[j][0])
                j += 1
                if udmf and lumps[j - 1][0] == "ENDMAP":
                    break
            return i, j
    return -1, -1


def _all_map_names(lumps: list[tuple[str, bytes]]) -> list[str]:
    return [lumps[i][0] for i in range(len(lumps) - 1)
            if lumps[i + 1][0] in ("THINGS", "TEXTMAP") and lumps[i][0] not in _MAP_LUMPS]


def _retexture_binary(sidedefs: bytes, pick) -> bytes:
    out = bytearray(sidedefs)
    for o in range(0, len(out) - len(out) % 30, 30):
        tex = pick()
        enc = tex.encode("ascii").ljust(8, b"\0")
        for slot in (4, 12, 20):  # upper, lower, middle texture names
            name = bytes(out[o + slot : o + slot + 8]).split(b"\0")[0]
            if name and name != b"-":
                out[o + slot : o + slot + 8] = enc
    return bytes(out)


def _retexture_udmf(text: str, pick) -> str:
    def side(m: re.Match) -> str:
        tex = pick()
        body = _TEX_FIELD.sub(lambda f: f.group(1) + (f.group(2) if f.group(2) in ("", "-") else tex)
                              + f.group(3), m.group(2))
        return m.group(1) + body + m.group(3)

    return _SIDEDEF_BLOCK.sub(side, text)


def retexture_wad(
    src: str | Path,
    dst: str | Path,
    *,
    seed: int,
    map_name: str = "MAP01",
    n_variants: int = 1,
    textures: Sequence[str] | None = None,
) -> Path:
    """Write a new WAD with ``n_variants`` randomly re-textured copies of one map.

    Every sidedef gets one texture drawn uniformly from ``textures`` (each of its upper,
    lower and middle slots that shows a texture, i.e. is not ``"-"``). Everything else in the
    map is copied byte for byte. The output maps are named ``MAP01..MAPnn``; non-map lumps
    of ``src`` (if any) are copied before them.

    Args:
        src: source WAD (Doom/Hexen binary or UDMF maps).
        dst: output path (its directory must exist); must differ from ``src``.
        seed: random seed; variant ``v`` uses ``SeedSequence([seed, v])``.
        map_name: map of ``src`` to re-texture (e.g. ``"MAP01"`` for SPTM's
            ``D3_battle_navigation_split.wad``, ``"MAP05"`` for the ``manymaps_test`` files).
        n_variants: number of output maps (1..99).
        textures: freedoom2 wall texture pool; default
            :data:`torchrl_sfl.envs.mazes.DEFAULT_TEXTURES`.

    Returns:
        ``dst`` as a :class:`~pathlib.Path`.

    Raises:
        FileNotFoundError: ``src`` missing or ``dst``'s directory missing.
        ValueError: unknown ``map_name`` (lists the maps), unknown texture, bad ``n_variants``.
    """
    src, dst = Path(src), Path(dst)
    lumps = read_wad(src)
    if not 1 <= int(n_variants) <= 99:
        raise ValueError(f"n_variants={n_variants} must be in [1, 99] (maps MAP01..MAP99)")
    pool = _check_textures(textures)
    start, end = _map_lump_span(lumps, map_name)
    if start < 0:
        raise ValueError(f"map_name={map_name!r} is not in {str(src)!r}; available maps: {_all_map_names(lumps)}")
    if not dst.parent.is_dir():
        raise FileNotFoundError(f"directory of {str(dst)!r} does not exist")
    if dst.resolve() == src.resolve():
        raise ValueError(f"dst={str(dst)!r} must differ from src (the source is never overwritten)")
    names = set(_all_map_names(lumps))
    extra: list[tuple[str, bytes]] = []
    i = 0
    while i < len(lumps):  # non-map lumps of the source
        if lumps[i][0] in names and i + 1 < len(lumps) and lumps[i + 1][0] in ("THINGS", "TEXTMAP"):
            i += 1
            while i < len(lumps) and lumps[i][0] in _MAP_LUMPS:
                i += 1
            continue
        if lumps[i][0] not in _MAP_LUMPS:
            extra.append(lumps[i])
        i += 1
    body = lumps[start + 1 : end]
    out = list(extra)
    for v in range(int(n_variants)):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(v)]))

        def pick(rng=rng) -> str:
            return pool[int(rng.integers(len(pool)))]

        out.append((f"MAP{v + 1:02d}", b""))
        for name, data in body:
            if name == "SIDEDEFS":
                data = _retexture_binary(data, pick)
            elif name == "TEXTMAP":
                data = _retexture_udmf(data.decode("latin1"), pick).encode("latin1")
            out.append((name, data))
    return write_wad(dst, out)
