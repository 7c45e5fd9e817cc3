"""The run folder's ``records.jsonl``: every finished sample, appended as it finishes, so a rerun
with the same ``--out`` skips what is already done (docs/design.md, Evaluation).

The first line holds what the records depend on (config, map, prior options); a rerun with other
settings is refused rather than mixing two runs in one report.  Each further line is one sample:
its full :class:`~anyvisloc_ros.tools.common.report.SampleRecord` (timings included) or its failed.jsonl
entry, and how many attempts it took.  The file is strict JSON Lines: a non-finite float is the
string ``"nan"``, ``"inf"`` or ``"-inf"``, so a record reads back bit for bit.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import fields
from pathlib import Path

import numpy as np

from anyvisloc_ros.errors import ConfigError
from anyvisloc_ros.tools.common.report import SampleRecord, json_text
from anyvisloc_ros.tools.common.runner import Outcome, SampleJob

__all__ = ['RECORDS_FILE', 'Checkpoint', 'record_from_json', 'record_to_json']

log = logging.getLogger(__name__)

RECORDS_FILE = 'records.jsonl'
FORMAT = 1


def _plain(v):
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)   # 'nan', 'inf', '-inf': float() reads each back
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


_CASTS = {'float': float, 'int': int, 'str': str, 'bool': bool}


def record_to_json(rec: SampleRecord) -> dict:
    return {f.name: _plain(getattr(rec, f.name)) for f in fields(SampleRecord)}


def record_from_json(d: dict) -> SampleRecord:
    kw = {}
    for f in fields(SampleRecord):
        v = d.get(f.name, f.default)
        if f.type == 'dict':
            kw[f.name] = {k: float(x) for k, x in v.items()}
        elif f.type.endswith('| None'):   # optional columns, e.g. hard_cases
            kw[f.name] = None if v is None else _CASTS[f.type.split('|')[0].strip()](v)
        else:
            kw[f.name] = _CASTS[f.type](v)
    return SampleRecord(**kw)


def _leaves(d: dict, prefix: str = '') -> dict:
    out = {}
    for k, v in d.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def _differences(a: dict, b: dict) -> list[str]:
    fa, fb = _leaves(a), _leaves(b)
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))


class Checkpoint:
    """``records.jsonl`` of one run folder, open for appending.  ``done`` maps a sample key
    (:attr:`SampleJob.key`) to its stored line."""

    def __init__(self, out_dir: Path, header: dict):
        self.path = Path(out_dir) / RECORDS_FILE
        self.done: dict[str, dict] = {}
        header = json.loads(json_text({'format': FORMAT, **header}, indent=None))
        if self.path.exists():
            self._load(header)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json_text(header, indent=None) + '\n')
        self._fh = open(self.path, 'a')

    def _load(self, header: dict):
        lines = self.path.read_text().splitlines()
        try:
            stored = json.loads(lines[0]) if lines else None
        except ValueError:
            stored = None
        if not isinstance(stored, dict) or stored.get('format') != FORMAT:
            raise ConfigError(f"{self.path}: not a records file of this version; use another --out or delete it")
        diff = _differences(stored, header)
        if diff:
            raise ConfigError(f"{self.path} was made with other settings ({', '.join(diff[:6])}"
                              f"{' ...' if len(diff) > 6 else ''} differ); use another --out or delete it")
        for n, line in enumerate(lines[1:], start=2):
            try:
                entry = json.loads(line)
                self.done[entry['sample']] = entry
            except (ValueError, KeyError, TypeError):
                # A run killed mid-write leaves a partial last line: that sample is simply redone.
                log.warning("%s line %d is unreadable; its sample will be run again", self.path, n)
        log.info("%s: %d samples already done", self.path, len(self.done))

    def __contains__(self, job: SampleJob) -> bool:
        return job.key in self.done

    def add(self, out: Outcome) -> None:
        entry = {'sample': out.job.key, 'attempts': out.attempts}
        if out.record is not None:
            entry['record'] = record_to_json(out.record)
        else:
            entry['bad'] = out.bad
        text = json_text(entry, indent=None)
        self._fh.write(text + '\n')
        self._fh.flush()   # a killed run keeps every sample it finished
        self.done[out.job.key] = json.loads(text)

    def outcome(self, job: SampleJob) -> Outcome:
        entry = self.done[job.key]
        rec = record_from_json(entry['record']) if 'record' in entry else None
        return Outcome(job, record=rec, bad=entry.get('bad'), attempts=int(entry.get('attempts', 1)))

    def close(self) -> None:
        self._fh.close()
