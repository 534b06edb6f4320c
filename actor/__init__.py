"""po4ao.actor."""
