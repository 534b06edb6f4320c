"""po4ao.plant.sim."""
