"""po4ao.analysis."""
