"""Global appearance descriptors (one module per descriptor).

Placeholder created by the paper-A descriptor helper; it deliberately imports nothing.
The lead replaces it with the registry (``DESCRIPTORS = {name: class}``,
``make_descriptor(name, **params)``), merging e.g.
:data:`fabplace.descriptors._registry_a.DESCRIPTORS_A`.

Modules: ``homomorphic`` (pre-treatment filter), ``fourier`` (Fourier Signature),
``hog`` (panoramic and perspective HOG), ``distances`` (euclidean / cosine /
correlation), plus the modules of the other descriptors.
"""
