"""The scenario presets, as TOML files (read by `po4ao.common.config`)."""
