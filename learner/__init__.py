"""po4ao.learner."""
