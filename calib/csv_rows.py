"""The one CSV decoder of sortcal's readers: UTF-8 text (a BOM allowed), any CSV line ends
(LF, CRLF, CR), quotes, read and decoded as it goes — a file is never held whole, a FIFO such
as ``<(…)`` works — and every failure an :class:`calib.errors.InputError` naming the file:
bytes that are not UTF-8 (with their offset from the text's start, after a BOM; a gzip or
UTF-16 file said as such), a NUL or a field over the csv module's limit (with the row), a file
larger than the readers accept.

:class:`CsvRows` is iterated once: ``(row, fields)`` with row 0 the header. Afterwards
``ends_with_line_end`` says whether the last byte ended a line: a file cut while it was written
(a recording stopped) ends inside its last row, so a reader can refuse it (docs/spec.md §10.2).
:func:`calib.session.decode_csv` (sessions, predict, the line's truth files) and
:func:`runtime.replay.read_stream` both read through it.
"""
from __future__ import annotations

import csv
import io

from calib.errors import InputError

CHUNK_BYTES = 1 << 16          # bytes decoded at a time
BOM = b"\xef\xbb\xbf"
_NOT_UTF8 = ((b"\x1f\x8b", "gzip-compressed: decompress it first (e.g. zcat)"),
             (b"\xff\xfe", "UTF-16 (a byte-order mark FF FE): save it as UTF-8"),
             (b"\xfe\xff", "UTF-16 (a byte-order mark FE FF): save it as UTF-8"))


class CsvRows:
    """``(row, fields)`` of a CSV file read from the binary file object ``fh`` (row 0 first,
    as :func:`csv.reader` gives them); at most ``limit`` bytes (None: no limit)."""

    def __init__(self, fh, source: str, limit: int | None = None):
        self.fh, self.source, self.limit = fh, source, limit
        self.ends_with_line_end = True     # (an empty file has no row to cut)
        self.last_line_unterminated = False   # the line the reader took last had no line end
        self._read = 0                     # bytes read
        self._offset = 0                   # of the text (after a BOM) decoded so far

    def __iter__(self):
        reader = csv.reader(self._text_lines())
        self._reader = reader
        try:
            yield from enumerate(reader)
        except csv.Error as exc:
            raise InputError(f"malformed CSV: {exc}", source=self.source,
                             row=max(reader.line_num - 1, 0) or None) from None

    def _chunk(self) -> bytes:
        try:
            data = self.fh.read(CHUNK_BYTES)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", source=self.source) from None
        self._read += len(data)
        if self.limit is not None and self._read > self.limit:
            raise InputError(f"larger than {self.limit >> 30} GiB: not a file sortcal reads (a "
                             "device such as /dev/zero?)", source=self.source)
        return data

    def _text_lines(self):
        """The file's lines (line ends kept), decoded a chunk of whole lines at a time."""
        pending, first = b"", True
        while True:
            data = self._chunk()
            at_end = not data
            block = pending + data
            if first and (len(block) >= 3 or at_end):
                first = False
                if block.startswith(BOM):
                    block = block[3:]
                else:
                    self._refuse_known_encodings(block)
            if first:
                pending = block
                continue
            cut = len(block) if at_end else _last_line_end(block)
            text = self._decode(block[:cut])
            pending = block[cut:]
            if at_end:
                self.ends_with_line_end = not block or block[-1:] in (b"\n", b"\r")
            if not at_end:
                yield from io.StringIO(text, newline="")
                continue
            lines = io.StringIO(text, newline="").readlines()
            for k, line in enumerate(lines):
                if k == len(lines) - 1 and not self.ends_with_line_end:
                    self.last_line_unterminated = True
                yield line
            return

    def _refuse_known_encodings(self, head: bytes) -> None:
        for magic, what in _NOT_UTF8:
            if head.startswith(magic):
                raise InputError(f"not a UTF-8 text file: {what}", source=self.source)

    def _decode(self, raw: bytes) -> str:
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InputError(f"not a UTF-8 text file (byte {self._offset + exc.start})",
                             source=self.source) from None
        self._offset += len(raw)
        return text


def _last_line_end(block: bytes) -> int:
    """Where the block's last whole line ends (0: no line end yet). A CR as the block's last
    byte may be the first half of a CRLF: the line ends before it."""
    k = block.rfind(b"\n")
    if k >= 0:
        return k + 1
    k = block.rfind(b"\r", 0, len(block) - 1)
    return k + 1
