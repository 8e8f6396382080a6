"""A real two-tier testbed for `viresad experiment --backend cgroup`.

A small auction site in the spirit of RUBiS (web tier: a WSGI app under gunicorn; db tier:
a private PostgreSQL cluster), each tier in its own cgroup capped by viresad's ControlLoop
through the CgroupBackend, driven by closed-loop clients walking RUBiS's browsing mix.
See viresad/lab/testbed/README.md; the entry is `viresad.lab.testbed.run` (not imported
here, so that gunicorn importing `viresad.lab.testbed.app` loads no more than the app).

`browse_only_transitions.txt` is from the RUBiS distribution: Copyright 2002 Rice
University (E. Cecchet, J. Marguerite), BSD-style licence; published results obtained with
it must cite Rice University and the developers (see viresad/lab/testbed/README.md).
"""
