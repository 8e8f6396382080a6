"""A real two-tier testbed for `viresad experiment --backend cgroup`.

A small auction site in the spirit of RUBiS (web tier: a WSGI app under gunicorn; db tier:
a private PostgreSQL cluster), each tier in its own cgroup capped by viresad's ControlLoop
through the CgroupBackend, driven by closed-loop clients walking RUBiS's browsing mix.
See viresad/lab/testbed/README.md and `viresad.lab.testbed.run`.

`browse_only_transitions.txt` is from the RUBiS distribution: Copyright 2002 Rice
University (E. Cecchet, J. Marguerite), BSD-style licence; published results obtained with
it must cite Rice University and the developers (see viresad/lab/testbed/README.md).
"""

from .run import run_testbed, run_testbed_controller, testbed_available

__all__ = ["run_testbed", "run_testbed_controller", "testbed_available"]
