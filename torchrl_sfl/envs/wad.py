"""Reading and writing WAD files and the maps in them, without any external tool.

* :func:`read_wad` / :func:`write_wad`: the lumps of a WAD (``PWAD`` or ``IWAD``).
* :func:`wad_map_names`, :func:`read_map`: the maps of a WAD, read into :class:`MapData`
  (vertices, lines and flags, sidedef textures and sectors, sector heights, things):

  - Doom and Hexen binary maps (``VERTEXES``, ``LINEDEFS``, ``SIDEDEFS``, ``SECTORS``,
    ``THINGS``); a map with a ``BEHAVIOR`` lump is Hexen format;
  - UDMF maps (``TEXTMAP``, :func:`parse_udmf`), as written by :mod:`torchrl_sfl.envs.mazes`.

* :func:`freedoom2_textures` / :func:`freedoom2_flats`: the wall textures and flats of the
  ``freedoom2.wad`` bundled with ViZDoom.

:meth:`MapData.blocking_walls` gives the lines that block the player (one-sided, flagged
blocking, or two-sided with a floor step over 24 units or an opening under 56 units: the
Doom player's step height and height); :class:`~torchrl_sfl.envs.geometry.MapGeometry` is
built from them.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "MapData",
    "read_wad",
    "write_wad",
    "wad_map_names",
    "read_map",
    "freedoom2_textures",
    "freedoom2_flats",
    "parse_udmf",
]

# Doom constants (p_local.h / info.c): step height 24, player height 56, radius 16.
_STEP_HEIGHT = 24.0
_PLAYER_HEIGHT = 56.0
_MAP_LUMPS = {
    "THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SEGS", "SSECTORS", "NODES", "SECTORS",
    "REJECT", "BLOCKMAP", "BEHAVIOR", "SCRIPTS", "TEXTMAP", "ZNODES", "DIALOGUE", "ENDMAP",
}


# ----------------------------------------------------------------------------------------
# WAD files
# ----------------------------------------------------------------------------------------
def read_wad(path: str | Path) -> list[tuple[str, bytes]]:
    """Read a WAD file into its ordered list of ``(lump name, data)``.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file is not an IWAD/PWAD, or is truncated or corrupt (its
            directory or a lump lies outside the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"WAD file not found: {str(path)!r}")
    data = path.read_bytes()
    if len(data) < 12 or data[:4] not in (b"IWAD", b"PWAD"):
        raise ValueError(f"{str(path)!r} is not a WAD file (expected an IWAD/PWAD header)")
    n, off = struct.unpack_from("<ii", data, 4)
    if n == 0:
        return []
    if n < 0 or off < 12 or off + 16 * n > len(data):
        raise ValueError(f"{str(path)!r} is truncated or not a WAD: its header names {n} lumps in a directory at "
                         f"byte {off}, but the file has {len(data)} bytes")
    directory = np.frombuffer(data, dtype=np.dtype([("lo", "<i4"), ("size", "<i4"), ("name", "S8")]), count=n,
                              offset=off)
    lo, size = directory["lo"].astype(np.int64), directory["size"].astype(np.int64)
    bad = (size < 0) | ((size > 0) & ((lo < 0) | (lo + size > len(data))))  # markers have no data
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{str(path)!r} is truncated or not a WAD: lump {i} "
                         f"({directory['name'][i].decode('latin1')!r}) at byte {int(directory['lo'][i])} with "
                         f"{int(directory['size'][i])} bytes lies outside the file's {len(data)} bytes")
    return [(name.rstrip(b"\0").decode("latin1").upper(), data[lo : lo + size])
            for lo, size, name in directory.tolist()]


def write_wad(path: str | Path, lumps: Iterable[tuple[str, bytes]], *, ident: bytes = b"PWAD") -> Path:
    """Write ``(name, data)`` lumps to a WAD file (directory at the end) and return its path."""
    path = Path(path)
    body = bytearray()
    directory = bytearray()
    for name, data in lumps:
        enc = name.upper().encode("latin1")
        if len(enc) > 8:
            raise ValueError(f"lump name {name!r} is longer than 8 characters")
        directory += struct.pack("<ii8s", 12 + len(body), len(data), enc)
        body += data
    n = len(directory) // 16
    header = ident + struct.pack("<ii", n, 12 + len(body))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(bytes(header) + bytes(body) + bytes(directory))
    tmp.replace(path)
    return path


def _map_index(lumps: Sequence[tuple[str, bytes]]) -> dict[str, dict[str, bytes]]:
    """Group map lumps by map marker: ``{"MAP01": {"LINEDEFS": ..., ...}}``."""
    maps: dict[str, dict[str, bytes]] = {}
    i = 0
    while i < len(lumps):
        name = lumps[i][0]
        nxt = lumps[i + 1][0] if i + 1 < len(lumps) else ""
        if nxt in ("THINGS", "TEXTMAP") and name not in _MAP_LUMPS:
            group: dict[str, bytes] = {}
            j = i + 1
            udmf = nxt == "TEXTMAP"
            while j < len(lumps) and lumps[j][0] in _MAP_LUMPS:
                if lumps[j][0] in group and not udmf:
                    break
                group[lumps[j][0]] = lumps[j][1]
                j += 1
                if udmf and lumps[j - 1][0] == "ENDMAP":
                    break
            maps[name] = group
            i = j
        else:
            i += 1
    return maps


def wad_map_names(path: str | Path) -> list[str]:
    """Names of the maps (``MAP01``, ``E1M1``, ...) in a WAD, in file order."""
    return list(_map_index(read_wad(path)))


def _lump_names(data: bytes, offsets: Iterable[int]) -> list[str]:
    return [data[o : o + 8].split(b"\0")[0].decode("latin1").upper() for o in offsets]


@lru_cache(maxsize=1)
def _freedoom2_lumps() -> tuple[tuple[str, bytes], ...]:
    import vizdoom  # noqa: PLC0415  (optional dependency)

    return tuple(read_wad(Path(vizdoom.__file__).parent / "freedoom2.wad"))


@lru_cache(maxsize=1)
def freedoom2_textures() -> frozenset[str]:
    """Wall texture names defined in the freedoom2 IWAD bundled with ``vizdoom``."""
    names: set[str] = set()
    for name, data in _freedoom2_lumps():
        if name in ("TEXTURE1", "TEXTURE2"):
            (k,) = struct.unpack_from("<i", data, 0)
            offs = struct.unpack_from(f"<{k}i", data, 4)
            names.update(_lump_names(data, offs))
    return frozenset(names)


@lru_cache(maxsize=1)
def freedoom2_flats() -> frozenset[str]:
    """Floor/ceiling flat names in the freedoom2 IWAD bundled with ``vizdoom``."""
    names = [n for n, _ in _freedoom2_lumps()]
    start = next(i for i, n in enumerate(names) if n in ("F_START", "FF_START"))
    end = next(i for i, n in enumerate(names) if n in ("F_END", "FF_END"))
    return frozenset(n for n in names[start + 1 : end] if not n.endswith(("_START", "_END")))


# ----------------------------------------------------------------------------------------
# Map parsing (binary Doom/Hexen and UDMF)
# ----------------------------------------------------------------------------------------
_UDMF_TOKEN = re.compile(
    r'\s*(?:(?P<comment>//[^\n]*|/\*.*?\*/)|(?P<str>"(?:[^"\\]|\\.)*")|(?P<word>[A-Za-z_][A-Za-z0-9_]*)'
    r"|(?P<num>[+-]?(?:0x[0-9A-Fa-f]+|\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?))|(?P<sym>[{}=;]))",
    re.S,
)


def parse_udmf(text: str) -> tuple[dict[str, object], list[tuple[str, dict[str, object]]]]:
    """Parse UDMF ``TEXTMAP`` text into ``(global assignments, [(block type, fields)])``."""
    tokens: list[object] = []
    pos = 0
    text = text.rstrip()
    while pos < len(text):
        m = _UDMF_TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            raise ValueError(f"UDMF parse error near {text[pos:pos + 40]!r}")
        pos = m.end()
        if m.group("comment"):
            continue
        if m.group("str") is not None:
            tokens.append(("s", bytes(m.group("str")[1:-1], "latin1").decode("unicode_escape")))
        elif m.group("word") is not None:
            w = m.group("word")
            tokens.append(("v", w.lower() == "true") if w.lower() in ("true", "false") else ("w", w))
        elif m.group("num") is not None:
            s = m.group("num")
            val: float | int = int(s, 16) if s.lower().startswith(("0x", "+0x", "-0x")) else (
                float(s) if any(c in s for c in ".eE") else int(s))
            tokens.append(("v", val))
        else:
            tokens.append(("y", m.group("sym")))
    glob: dict[str, object] = {}
    blocks: list[tuple[str, dict[str, object]]] = []
    i = 0
    while i < len(tokens):
        kind, val = tokens[i]
        if kind != "w":
            raise ValueError(f"UDMF parse error: unexpected token {val!r}")
        if tokens[i + 1] == ("y", "="):
            glob[str(val).lower()] = tokens[i + 2][1]
            i += 4
            continue
        if tokens[i + 1] != ("y", "{"):
            raise ValueError(f"UDMF parse error after {val!r}")
        fields: dict[str, object] = {}
        i += 2
        while tokens[i] != ("y", "}"):
            key = str(tokens[i][1]).lower()
            fields[key] = tokens[i + 2][1]
            i += 4
        blocks.append((str(val).lower(), fields))
        i += 1
    return glob, blocks


@dataclass
class MapData:
    """Raw map content (one map of a WAD), enough for geometry and re-texturing.

    Attributes:
        fmt: ``"doom"``, ``"hexen"`` or ``"udmf"``.
        vertices: ``(V, 2)`` float map coordinates.
        lines: ``(L, 4)`` int ``v1, v2, sidefront, sideback`` (-1 for none).
        line_flags: ``(L,)`` int; bit 0 = blocking (also set for UDMF ``blocking``/``blockplayers``).
        side_textures: per sidedef, the ``(upper, lower, middle)`` texture names (``"-"`` = none).
        side_sectors: ``(S,)`` int sector index of each sidedef.
        sectors: ``(K, 2)`` float floor and ceiling heights.
        things: ``(T, 4)`` float ``x, y, angle, type``.
    """

    fmt: str
    vertices: np.ndarray
    lines: np.ndarray
    line_flags: np.ndarray
    side_textures: list[tuple[str, str, str]]
    side_sectors: np.ndarray
    sectors: np.ndarray
    things: np.ndarray

    def blocking_walls(self) -> tuple[np.ndarray, np.ndarray]:
        """Blocking segments ``(N, 2, 2)`` and a mask of the one-sided ones (open side right)."""
        v = self.vertices
        front, back = self.lines[:, 2], self.lines[:, 3]
        one_sided = (back < 0) | (front < 0)
        block = one_sided | ((self.line_flags & 1) != 0)
        two = ~one_sided
        if two.any() and len(self.sectors):
            fs = self.side_sectors[np.clip(front, 0, None)]
            bs = self.side_sectors[np.clip(back, 0, None)]
            ff, fc = self.sectors[fs, 0], self.sectors[fs, 1]
            bf, bc = self.sectors[bs, 0], self.sectors[bs, 1]
            step = np.abs(ff - bf) > _STEP_HEIGHT
            low = (np.minimum(fc, bc) - np.maximum(ff, bf)) < _PLAYER_HEIGHT
            block |= two & (step | low)
        seg = np.stack([v[self.lines[:, 0]], v[self.lines[:, 1]]], axis=1)
        # a line with only a back side has its open side on the left: flip it
        flip = (front < 0) & (back >= 0)
        seg[flip] = seg[flip][:, ::-1]
        return seg[block].astype(float), one_sided[block]


def _read_binary_map(group: dict[str, bytes]) -> MapData:
    hexen = "BEHAVIOR" in group
    vx = np.frombuffer(group["VERTEXES"], dtype="<i2").reshape(-1, 2).astype(float)
    if hexen:
        dt = np.dtype([("v1", "<u2"), ("v2", "<u2"), ("flags", "<u2"), ("special", "u1"),
                       ("args", "u1", 5), ("front", "<u2"), ("back", "<u2")])
    else:
        dt = np.dtype([("v1", "<u2"), ("v2", "<u2"), ("flags", "<u2"), ("special", "<u2"),
                       ("tag", "<u2"), ("front", "<u2"), ("back", "<u2")])
    ld = np.frombuffer(group["LINEDEFS"], dtype=dt)
    none = lambda a: np.where(a == 0xFFFF, -1, a.astype(np.int64))  # noqa: E731
    lines = np.stack([ld["v1"].astype(np.int64), ld["v2"].astype(np.int64),
                      none(ld["front"]), none(ld["back"])], axis=1)
    sd = group["SIDEDEFS"]
    n_sides = len(sd) // 30
    textures, sectors_of = [], np.zeros(n_sides, np.int64)
    for i in range(n_sides):
        o = 30 * i
        up, lo, mid = _lump_names(sd, (o + 4, o + 12, o + 20))
        textures.append((up, lo, mid))
        (sectors_of[i],) = struct.unpack_from("<H", sd, o + 28)
    sec = np.frombuffer(group["SECTORS"], dtype=np.dtype([("floor", "<i2"), ("ceil", "<i2"),
                                                          ("rest", "V22")]))
    sectors = np.stack([sec["floor"], sec["ceil"]], axis=1).astype(float)
    th = group.get("THINGS", b"")
    if hexen:
        tdt = np.dtype([("tid", "<i2"), ("x", "<i2"), ("y", "<i2"), ("z", "<i2"), ("angle", "<i2"),
                        ("type", "<i2"), ("flags", "<i2"), ("special", "u1"), ("args", "u1", 5)])
    else:
        tdt = np.dtype([("x", "<i2"), ("y", "<i2"), ("angle", "<i2"), ("type", "<i2"),
                        ("flags", "<i2")])
    t = np.frombuffer(th[: len(th) // tdt.itemsize * tdt.itemsize], dtype=tdt)
    things = np.stack([t["x"], t["y"], t["angle"], t["type"]], axis=1).astype(float).reshape(-1, 4)
    return MapData("hexen" if hexen else "doom", vx, lines, ld["flags"].astype(np.int64),
                   textures, sectors_of, sectors, things)


def _read_udmf_map(text: str) -> MapData:
    _, blocks = parse_udmf(text)
    verts, lines, flags, tex, secs_of, sectors, things = [], [], [], [], [], [], []
    for kind, f in blocks:
        if kind == "vertex":
            verts.append((float(f["x"]), float(f["y"])))
        elif kind == "linedef":
            lines.append((int(f["v1"]), int(f["v2"]), int(f.get("sidefront", -1)),
                          int(f.get("sideback", -1))))
            flags.append(1 if (f.get("blocking") or f.get("blockplayers") or f.get("blockeverything")) else 0)
        elif kind == "sidedef":
            tex.append(tuple(str(f.get(k, "-")).upper() for k in ("texturetop", "texturebottom",
                                                                   "texturemiddle")))
            secs_of.append(int(f["sector"]))
        elif kind == "sector":
            sectors.append((float(f.get("heightfloor", 0)), float(f.get("heightceiling", 0))))
        elif kind == "thing":
            things.append((float(f["x"]), float(f["y"]), float(f.get("angle", 0)), float(f["type"])))
    return MapData("udmf", np.asarray(verts, float).reshape(-1, 2), np.asarray(lines, np.int64).reshape(-1, 4),
                   np.asarray(flags, np.int64), tex, np.asarray(secs_of, np.int64),
                   np.asarray(sectors, float).reshape(-1, 2), np.asarray(things, float).reshape(-1, 4))


def read_map(path: str | Path, map_name: str = "MAP01") -> MapData:
    """Read one map of a WAD (binary Doom/Hexen or UDMF).

    Raises:
        FileNotFoundError: if the WAD does not exist.
        ValueError: if ``map_name`` is not in the WAD (the message lists the maps it has).
    """
    maps = _map_index(read_wad(path))
    key = map_name.upper()
    if key not in maps:
        raise ValueError(f"map_name={map_name!r} is not in {str(path)!r}; available maps: {list(maps)}")
    group = maps[key]
    if "TEXTMAP" in group:
        return _read_udmf_map(group["TEXTMAP"].decode("latin1"))
    missing = {"VERTEXES", "LINEDEFS", "SIDEDEFS", "SECTORS"} - set(group)
    if missing:
        raise ValueError(f"map {map_name!r} in {str(path)!r} lacks lumps {sorted(missing)}")
    record = {"VERTEXES": 4, "LINEDEFS": 16 if "BEHAVIOR" in group else 14, "SIDEDEFS": 30, "SECTORS": 26}
    for lump, size in record.items():
        if len(group[lump]) % size:
            raise ValueError(f"map {map_name!r} in {str(path)!r} is truncated or corrupt: its {lump} lump has "
                             f"{len(group[lump])} bytes, not a multiple of its {size}-byte records")
    return _read_binary_map(group)
