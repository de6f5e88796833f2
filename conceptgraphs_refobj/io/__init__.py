"""File formats: the host's saved map, the reference library, atomic writes."""
