"""The bridge firmware in C99 (fw.h): sources, generated tables, host build and ctypes wrapper.

`cdevice.CFirmwareDevice` runs the host build behind ControlTableDevice's interface;
`build.host_library` compiles it; `gen_tables.render` writes the C tables from control_table.py.
See docs/firmware.md.
"""
