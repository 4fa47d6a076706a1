"""The dataset reader kit: what the core's formats are built with, public for a plugin's own.

A reader parses its files into :class:`RawScene` / :class:`RawFrame` (class *names*, OBBs and the
file and line of each instance) and calls :func:`finish`, which settles the class table once
(the ``classes`` argument, the format's own list, the LOOP sidecar, the names met) and raises a
:class:`FormatError` at the file and line of an instance of an unknown class. A writer calls
:func:`check_writable`, builds a :class:`WritePlan` (every byte formatted in memory first, no
file outside the output folder) and commits it. Paths that leave the dataset root are refused
(:func:`check_relative`, :func:`check_folder_name`). The details of each function are in
``loop_core/data/formats/_common.py`` (where they live, beside the core's formats) and in
``docs/formats.md``.

:class:`Format` bundles a reader, a writer and an optional sniffer into an object that meets
:class:`loop_core.contracts.DatasetFormat`::

    from loop_core.hookspecs import hookimpl
    from loop_core.kit.formats import Format

    @hookimpl
    def loop_dataset_formats():
        return {"csv_obb": Format("csv_obb", read, write, "one CSV per scene", sniff=sniff)}
"""

from __future__ import annotations

from loop_core.data.errors import FormatError
from loop_core.data.formats._common import (IMAGE_EXTENSIONS, Format, SIDECAR_FILE, SIDECAR_FORMAT,
                                            RawFrame, RawScene, Sidecar, WritePlan, check_boxes,
                                            check_folder_name, check_integer, check_relative,
                                            check_scene, check_unique_images, check_writable,
                                            class_from_row, class_row, clean_name, coerce_classes,
                                            find_image, finish, fmt, folder_name_problem,
                                            image_size, item_lines, key_line, load_class_file,
                                            load_yaml, names_from_mapping, parse_class_list,
                                            parse_floats, read_sidecar, read_text, relative_path_problem,
                                            relpath, resolve_class_table, sidecar_text, unique_names)


__all__ = ["FormatError", "Format", "IMAGE_EXTENSIONS", "RawFrame", "RawScene", "SIDECAR_FILE",
           "SIDECAR_FORMAT", "Sidecar", "WritePlan", "check_boxes", "check_folder_name",
           "check_integer", "check_relative", "check_scene", "check_unique_images",
           "check_writable", "class_from_row", "class_row", "clean_name", "coerce_classes",
           "find_image", "finish", "fmt", "folder_name_problem", "image_size", "item_lines",
           "key_line", "load_class_file", "load_yaml", "names_from_mapping", "parse_class_list",
           "parse_floats", "read_sidecar", "read_text", "relative_path_problem", "relpath",
           "resolve_class_table", "sidecar_text", "unique_names"]
