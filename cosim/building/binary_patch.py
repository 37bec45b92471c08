"""Mend a defect of pythonfmu 0.7.0's Linux FMU binary at build time.

pythonfmu keeps its interpreter guard in a static ``std::shared_ptr`` and also
resets that pointer from a library destructor (``onLibraryUnload``, an
``__attribute__((destructor))`` function).  On Linux the C++ static
destructors run first, at ``exit`` or ``dlclose``, so the destructor function
then releases a control block that is already freed.  Depending on what the
heap holds at that moment the process exits normally or aborts with
``corrupted double-linked list``: any host that loaded such an FMU can die
after its work is done, with a non-zero exit status.  (On Windows the
``DllMain`` runs before the C runtime's destructors, so the reset comes first
and is harmless.)

The static destructor alone tears the interpreter guard down correctly, so
the mend turns ``onLibraryUnload`` into an immediate return.  The function
is found by name in the library's symbol table and its code is checked
before a single instruction is changed; a library of another layout is
refused rather than guessed at.
"""

import struct

__all__ = ["UNLOAD_SYMBOL", "BinaryPatchError", "mend_exit_double_release", "is_mended"]

#: Mangled name of ``(anonymous namespace)::onLibraryUnload()``.
UNLOAD_SYMBOL = "_ZN12_GLOBAL__N_115onLibraryUnloadEv"

_ENDBR64 = b"\xf3\x0f\x1e\xfa"
_JMP_REL32 = 0xE9
_RET_AND_NOPS = b"\xc3\x90\x90\x90\x90"  # same length as the jmp rel32 it replaces

_SHT_SYMTAB = 2


class BinaryPatchError(ValueError):
    """The library is not one whose layout the mend knows."""


def _sections(data):
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise BinaryPatchError("not a little-endian 64-bit ELF shared library")
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    if shentsize != 64 or shoff + shnum * 64 > len(data):
        raise BinaryPatchError("the ELF section table is truncated or malformed")
    sections = []
    for index in range(shnum):
        fields = struct.unpack_from("<IIQQQQIIQQ", data, shoff + index * 64)
        _, sh_type, _, addr, offset, size, link, _, _, entsize = fields
        sections.append((sh_type, addr, offset, size, link, entsize))
    return sections


def _symbol_file_offset(data, name):
    """File offset of the code of the symbol ``name``, or None if it is absent."""
    sections = _sections(data)
    wanted = name.encode()
    for sh_type, _, offset, size, link, entsize in sections:
        if sh_type != _SHT_SYMTAB or entsize != 24 or link >= len(sections):
            continue
        strtab_offset = sections[link][2]
        for entry in range(offset, offset + size, 24):
            st_name, _, _, st_shndx, st_value, _ = struct.unpack_from("<IBBHQQ", data, entry)
            start = strtab_offset + st_name
            if data[start:start + len(wanted) + 1] != wanted + b"\0":
                continue
            if not 0 < st_shndx < len(sections):
                raise BinaryPatchError(f"{name} is not defined in a section of the library")
            _, sec_addr, sec_offset, sec_size, _, _ = sections[st_shndx]
            file_offset = st_value - sec_addr + sec_offset
            if not sec_offset <= file_offset < sec_offset + sec_size:
                raise BinaryPatchError(f"{name} lies outside its section")
            return file_offset
    return None


def _jump_offset(data, start):
    """Offset of the ``jmp`` that forwards ``onLibraryUnload``, and whether it is already a return."""
    at = start + len(_ENDBR64) if data[start:start + 4] == _ENDBR64 else start
    code = data[at:at + len(_RET_AND_NOPS)]
    if code == _RET_AND_NOPS:
        return at, True
    if len(code) == len(_RET_AND_NOPS) and code[0] == _JMP_REL32:
        return at, False
    raise BinaryPatchError(f"{UNLOAD_SYMBOL} does not start with the expected forwarding jump "
                           f"(found {code.hex(' ')}); this pythonfmu build is not known to the mend")


def is_mended(data):
    """Whether a library no longer runs ``onLibraryUnload``'s second release.

    A library without that function has nothing to mend and counts as mended.
    """
    start = _symbol_file_offset(data, UNLOAD_SYMBOL)
    return start is None or _jump_offset(data, start)[1]


def mend_exit_double_release(data):
    """The library ``data`` (bytes) with ``onLibraryUnload`` reduced to a return.

    Returns ``data`` unchanged when the library has no such function or is
    already mended.

    Raises
    ------
    BinaryPatchError
        If ``data`` is not a 64-bit ELF library or the function's code is not
        the forwarding jump of pythonfmu 0.7.0.
    """
    start = _symbol_file_offset(data, UNLOAD_SYMBOL)
    if start is None:
        return data
    at, mended = _jump_offset(data, start)
    if mended:
        return data
    return data[:at] + _RET_AND_NOPS + data[at + len(_RET_AND_NOPS):]
