"""A federation of separate processes on Flower's deployment runtime.

The server and every site run as their own processes: a SuperLink, one SuperNode per site
(each given its own site directory), and the ServerApp and ClientApp of ``app/``, which
carry the project's own secure aggregation (``privacy.secagg``) over Flower's Message API.

- :mod:`fedskill.deploy.site`: what a site directory holds (its identity key, its input),
  and the server's roster of the sites' public keys.
- :mod:`fedskill.deploy.secagg_app`: the ServerApp and ClientApp of one secure
  aggregation instance.
- :mod:`fedskill.deploy.local`: a whole federation on one machine, as subprocesses.
"""
