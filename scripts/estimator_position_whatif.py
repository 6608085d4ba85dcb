#!/usr/bin/env python3
"""What if the law used the estimator's position (est.q) instead of the raw sample? A proposal, measured.

Run from the repository root, e.g.
  .venv/bin/python scripts/estimator_position_whatif.py --estimators kalman+tau_j --sensors ideal,17 \
      --delays 0,1 --margin-sensors ''
Same arguments as `cdr-rt estimators`; the only difference is that every controller update gets
Measurement(q = est.q) - the estimate at the current instant, which with a delayed sensor is
carried over the delay through the model - instead of the sample the study runner measured. This
wraps Controller.update for the length of this script (the study runner and the loop are not
changed here); the change it measures is one line in each: Measurement(diff.q, ...).
"""

from __future__ import annotations

import sys

import cdr_rt.study.runner as study
from cdr_rt.controllers import Measurement
from cdr_rt.controllers.base import Controller
from cdr_rt.study.estimator_compare import main

_made = {}
_make = study.make_estimator
_update = Controller.update


def _make_and_keep(*args, **kwargs):
    est = _make(*args, **kwargs)
    _made["est"] = est
    return est


def _update_with_estimate(self, m, r):
    est = _made.get("est")
    q = getattr(est, "q", None)
    if q is not None and getattr(est, "_z", None) is not None:
        m = Measurement(q, m.qd, m.qdd, m.tau_last)
    return _update(self, m, r)


if __name__ == "__main__":
    study.make_estimator = _make_and_keep
    Controller.update = _update_with_estimate
    raise SystemExit(main(sys.argv[1:]))
