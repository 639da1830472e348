"""Host-side truth: the float reference (plant, controllers, simulation) and the cffi build of the C law."""
