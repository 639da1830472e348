"""The firmware sources (installed as the package ``uprise_firmware``, so that `codegen build`
works from an installed wheel too). Not Python: C, headers and linker scripts; see
docs/firmware.md. ``codegen.paths.FIRMWARE_DIR`` finds this folder."""
