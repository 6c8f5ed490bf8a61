"""``tmd-bayes compare-samplers``: ESS per second of NUTS, DEMetropolisZ and the hand-written MH."""

from __future__ import annotations

from tmd_bayes.workflows.compare_samplers import __doc__ as _doc, add_arguments, run


def register(sub):
    p = sub.add_parser("compare-samplers", help="ESS per second of NUTS, DEMetropolisZ and the hand-written MH",
                       description=_doc.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run)
