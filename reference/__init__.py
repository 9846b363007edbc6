"""The naive reference: the thesis' exploration as its pseudo-code reads, with the thesis' own tools.

``reference.exploration`` holds Algorithms 2, 3 and 4 and the episode loop around them,
``reference.compression`` the two compressions of a (state, action) pair (sklearn's PCA, a torch
autoencoder). Of the engine it uses only the physics and the parameters (engine.env,
engine.config): it is written apart from the engine it checks (tests/test_equivalence.py,
docs/fidelity.md).
"""
