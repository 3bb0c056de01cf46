"""salvage: a copy of a damaged storage file that can be opened, for ``BagReader`` to read what is left."""
from __future__ import annotations

import shutil
import struct
from pathlib import Path


_MCAP_MAGIC = b'\x89MCAP0\r\n'
_MCAP_FOOTER = b'\x02' + struct.pack('<Q', 20) + struct.pack('<QQI', 0, 0, 0) + _MCAP_MAGIC


def repair_mcap(source: Path, target: Path) -> tuple[int, int]:
    """Copy the complete top-level records of a damaged mcap file and close it with a footer.

    Records are ``opcode (1 byte) + length (uint64 LE) + body``; the copy stops at the first record
    that runs past the end of the file (or a footer). Returns (bytes kept, bytes in the source).
    """
    data = source.read_bytes()
    if data[:8] != _MCAP_MAGIC:
        raise ValueError('not an mcap file (bad magic)')
    offset = 8
    while offset + 9 <= len(data):
        opcode = data[offset]
        (length,) = struct.unpack_from('<Q', data, offset + 1)
        end = offset + 9 + length
        if opcode in (0x02, 0x0F) or end > len(data):  # footer / data-end: summary follows
            break
        offset = end
    target.write_bytes(data[:offset] + _MCAP_FOOTER)
    return offset, len(data)


def repair_sqlite(source: Path, target: Path) -> tuple[int, int]:
    """Copy a truncated sqlite3 file, cut to whole pages, with the header's page count fixed.

    SQLite refuses a file shorter than the page count in its header; with the count matching the
    file, the surviving pages are readable. Returns (bytes kept, bytes in the source).
    """
    data = bytearray(source.read_bytes())
    if data[:16] != b'SQLite format 3\x00':
        raise ValueError('not an sqlite3 file (bad header)')
    (page_size,) = struct.unpack_from('>H', data, 16)
    page_size = 65536 if page_size == 1 else page_size
    pages = len(data) // page_size
    struct.pack_into('>I', data, 28, pages)
    target.write_bytes(bytes(data[:pages * page_size]))
    shutil.copymode(source, target)
    return pages * page_size, len(data)
