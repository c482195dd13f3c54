"""Multi-modal layer: CCM recordings, mass, scores, pipeline, CLI."""
