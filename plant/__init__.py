"""po4ao.plant."""
