"""Decoding VTK XML ``DataArray`` elements (the arrays of a ``.vtp`` file).

Shared by the mesh reader (:mod:`pipeline.io.mesh`, any uncompressed VTP) and the Slicer
export (:mod:`pipeline.export.slicer`, which reads back the report's VTP files).
"""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET

import numpy as np

from pipeline.errors import InputError

_VTK_TYPES = {"Float32": "<f4", "Float64": "<f8", "Int32": "<i4", "Int64": "<i8", "UInt32": "<u4", "UInt64": "<u8",
              "Int8": "<i1", "UInt8": "<u1"}


def decode_data_array(el: ET.Element, appended: bytes | None, header_dtype: str) -> np.ndarray:
    """The flat values of one ``<DataArray>`` (ascii, inline base64 binary or raw appended; not compressed).

    Args:
        el: the ``DataArray`` element (its ``type``, ``format`` and, when appended, ``offset``).
        appended: the decoded bytes after ``<AppendedData>``'s ``_``, or None when the file has none.
        header_dtype: the block-size header's dtype: ``"<u4"``, or ``"<u8"`` for ``header_type="UInt64"``.

    Raises:
        InputError: a format other than ascii, binary or appended (with appended data).
    """
    dt = np.dtype(_VTK_TYPES[el.get("type")])
    fmt = el.get("format", "ascii")
    hdt = np.dtype(header_dtype)
    if fmt == "ascii":
        return np.array((el.text or "").split(), dtype=dt)
    if fmt == "binary":
        raw = base64.b64decode("".join((el.text or "").split()))
        n = int(np.frombuffer(raw[: hdt.itemsize], dtype=hdt)[0])
        return np.frombuffer(raw[hdt.itemsize: hdt.itemsize + n], dtype=dt)
    if fmt == "appended" and appended is not None:
        off = int(el.get("offset", "0"))
        n = int(np.frombuffer(appended[off: off + hdt.itemsize], dtype=hdt)[0])
        return np.frombuffer(appended[off + hdt.itemsize: off + hdt.itemsize + n], dtype=dt)
    raise InputError(f"unsupported VTP data format {fmt!r}")
