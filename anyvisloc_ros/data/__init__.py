"""The data layer: dataset formats and map loaders over the core (docs/design.md, Layers).

``anyvisloc`` reads and writes AnyVisLoc scenes and samples, ``maps`` opens a reference map from
disk, ``priors`` makes the priors of dataset samples, ``synthetic`` generates scenes and views.
"""
__all__ = ['anyvisloc', 'maps', 'priors', 'synthetic']
