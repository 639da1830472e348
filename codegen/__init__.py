"""Code generation: the HSMC-TSS law as fixed-point (or float32) C from Jinja2 templates."""
