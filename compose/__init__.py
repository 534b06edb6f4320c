"""po4ao.compose."""
