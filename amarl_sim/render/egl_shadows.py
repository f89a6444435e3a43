"""The eglRenderer plugin's shadow map, switched off (or back on).

pybullet 3.2.7's eglRenderer draws a 4096 x 4096 shadow map before every camera image: the
plugin's copy of ``GLInstancingRenderer`` keeps it under a C++ global, ``bool useShadowMap =
true``; the plugin's ``setShadow`` stores a flag that nothing reads, and neither
``getCameraImage(shadow=0)`` nor ``configureDebugVisualizer(COV_ENABLE_SHADOWS, 0)`` reaches it.
On a GPU the map costs little. On Mesa's software rasteriser (llvmpipe) it is a fixed cost
that dominates a 640x480 frame: ``benchmarks/render_speed.py`` measured the bare overview image
at 24.6 frames/s with it and 45.7 without, in the same run. Its fixed box around the origin also
bands the floor of a plant larger than about 10 m.

The global is a plain variable of the plugin's shared library, local to it (not exported), so
:func:`shadow_switch` finds it by name in the library's ELF symbol table, finds where the
library is loaded from the address of a symbol it does export (its module initialiser), and
reads and writes the one byte there. Anything unexpected leaves the renderer as it is: a
library that is not a 64-bit little-endian ELF file, no symbol table, the symbol missing, not
a one-byte object in a writable section, or a value other than 0 or 1. The switch acts on
every client of the process (the plugin's code is loaded once), so the recorder sets it before
each image it renders.
"""

from __future__ import annotations

import ctypes
import functools
import mmap
import struct
from pathlib import Path

#: The plugin's global that gates the shadow-map pass.
SHADOW_FLAG = b"useShadowMap"
#: An exported symbol of the plugin, whose address tells where the library is loaded.
EXPORTED = b"PyInit_eglRenderer"
_SHT_SYMTAB = 2
_SHF_WRITE = 0x1
_STT_OBJECT = 1
_STT_FUNC = 2


class ShadowSwitch:
    """The plugin's shadow-map flag, at its address in this process."""

    def __init__(self, library: ctypes.CDLL, address: int) -> None:
        # The handle holds the library mapped (ctypes never closes it), so the address stays
        # valid after pybullet unloads the plugin from a client and loads it into another.
        self._library = library
        self._flag = ctypes.c_uint8.from_address(address)

    @property
    def on(self) -> bool:
        return bool(self._flag.value)

    def set(self, on: bool) -> None:
        self._flag.value = 1 if on else 0


def _symbols(data: mmap.mmap, names: tuple[bytes, ...]) -> dict[bytes, tuple[int, int, int, int]]:
    """``name -> (value, size, type, section flags)`` of ``names`` in the ELF file's .symtab."""
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:  # ELF64, little-endian
        return {}
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize)
                for i in range(shnum)]
    out: dict[bytes, tuple[int, int, int, int]] = {}
    for _, stype, _, _, offset, size, link, _, _, entsize in sections:
        if stype != _SHT_SYMTAB or entsize != 24:
            continue
        strtab = sections[link]
        strings = data[strtab[4] : strtab[4] + strtab[5]]
        wanted = {}
        for name in names:  # the names' offsets in the string table, then the symbols by offset
            at = strings.find(b"\0" + name + b"\0")
            if at >= 0:
                wanted[at + 1] = name
        for st_name, st_info, _, st_shndx, st_value, st_size in struct.iter_unpack(
            "<IBBHQQ", data[offset : offset + size]
        ):
            if st_name in wanted and 0 < st_shndx < len(sections):
                out[wanted[st_name]] = (st_value, st_size, st_info & 0xF, sections[st_shndx][2])
    return out


@functools.cache
def shadow_switch(plugin_path: str) -> ShadowSwitch | None:
    """The shadow-map switch of the loaded eglRenderer plugin at ``plugin_path``, or None where
    it cannot be found safely (see the module doc). Call it after the plugin is loaded."""
    try:
        with open(plugin_path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            found = _symbols(m, (SHADOW_FLAG, EXPORTED))
    except (OSError, ValueError, struct.error):
        return None
    flag, exported = found.get(SHADOW_FLAG), found.get(EXPORTED)
    if flag is None or exported is None:
        return None
    value, size, kind, section_flags = flag
    if (
        size != 1
        or kind != _STT_OBJECT
        or not section_flags & _SHF_WRITE
        or exported[2] != _STT_FUNC
    ):
        return None
    try:
        # The library the pybullet client loaded: dlopen hands back the same copy.
        library = ctypes.CDLL(str(Path(plugin_path)))
        init = getattr(library, EXPORTED.decode())
    except (OSError, AttributeError):
        return None
    base = ctypes.cast(init, ctypes.c_void_p).value - exported[0]
    switch = ShadowSwitch(library, base + value)
    if switch._flag.value not in (0, 1):
        return None  # not the flag this module knows
    return switch
