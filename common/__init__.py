"""po4ao.common."""
