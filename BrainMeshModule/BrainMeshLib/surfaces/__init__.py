"""Label map to nested, intersection-free surfaces: fields, contouring kernels, checks, settling, polish."""
