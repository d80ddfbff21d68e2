"""High-fidelity (HF) backends: what turns a design point and a load case into an HF run.

==============================  ==========================================================
module                          what it holds
==============================  ==========================================================
:mod:`dfsm_core.hf.base`        results (:class:`~dfsm_core.hf.base.CaseResult`), request
                                bundles, the backend protocols, designs and content keys
:mod:`dfsm_core.hf.reference`   ``reference``: the built-in reference plant with ROSCO
:mod:`dfsm_core.hf.openfast`    ``openfast``: OpenFAST on a case deck per design and case
:mod:`dfsm_core.hf.openfast_runner`  writing case decks, running and reading OpenFAST
:mod:`dfsm_core.hf.external`    ``external``: request bundles out, uploaded outputs in
:mod:`dfsm_core.hf.registry`    :func:`~dfsm_core.hf.registry.get_backend` by name
==============================  ==========================================================

The plant models the closed-loop engine drives are in :mod:`dfsm_core.plants`. This package
imports nothing on its own (``import dfsm_core.hf.base`` does not pull the backends in).
"""
