"""The driving section of the paper (section 4.4): pixel cost maps from top-down images.

Scenes and demonstrations come from a driving simulator (highway-env), rewards from image modules
composed along the context hierarchy (rule, then manoeuvre), and planning from a batched soft value
iteration over one 64 x 64 grid per image.
"""
