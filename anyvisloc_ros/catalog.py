"""The names of the local-feature extractors and matchers, and which matcher takes which features.

Pure data at the config layer: ``config`` validates names and pairings against it, and
``core.features.registry`` maps the same names to constructors, so a new extractor or matcher
is one line here plus one constructor there.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MatcherEntry:
    """A matcher, the extractors whose features it takes, and its ONNX model (None: numpy/OpenCV)."""

    takes: tuple[str, ...]
    model: str | None = None
    refines: bool = False      # strong enough to re-match the best candidates (``refine_matcher``)
    hint: str = ''             # what its name is shown with in the config's description


#: Extractor names a config may choose.  ONNX names are the manifest's; ``xfeat`` picks
#: ``xfeat_2048`` or ``xfeat_4096`` by the keypoint budget.
EXTRACTORS: tuple[str, ...] = ('xfeat', 'aliked_n16rot', 'aliked_t16', 'sift', 'orb')

#: Extractors whose descriptors do not change with an in-plane rotation: a view rectified at a
#: wrong heading still matches, so a heading search is pointless for them (docs/design.md,
#: Attitude search).
ROTATION_INVARIANT: tuple[str, ...] = ('aliked_n16rot', 'sift', 'orb')

#: Prefixes of further manifest extractor models that may be named directly (e.g. ``xfeat_2048``).
ONNX_EXTRACTOR_PREFIXES: tuple[str, ...] = ('xfeat_', 'aliked')

MATCHERS: dict[str, MatcherEntry] = {
    'mnn': MatcherEntry(takes=('xfeat', 'aliked_n16rot', 'aliked_t16', 'sift')),
    'lighterglue': MatcherEntry(takes=('xfeat',), model='lighterglue', refines=True, hint='xfeat'),
    'lightglue': MatcherEntry(takes=('aliked_n16rot', 'aliked_t16'), model='aliked_lightglue', refines=True,
                              hint='aliked'),
    'ratio': MatcherEntry(takes=('sift',), hint='sift'),
    'hamming': MatcherEntry(takes=('orb',), hint='orb'),
}

#: Other names a matcher answers to (the ONNX model's own name).
MATCHER_ALIASES: dict[str, str] = {'aliked_lightglue': 'lightglue'}

REFINE_MATCHERS: tuple[str, ...] = tuple(n for n, m in MATCHERS.items() if m.refines)


def matcher_doc() -> str:
    """The matcher list as the config describes it: each name with the features it is for."""
    return ', '.join(f"{n} ({m.hint})" if m.hint else n for n, m in MATCHERS.items())
