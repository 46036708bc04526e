"""Running sites apart: each site's own directory and identity, the roster of their public
keys, and one secure aggregation instance with the server and every site as separate
processes on Flower's deployment runtime.

- :mod:`fedskill.deploy.site`: ``fedskill-secure site init``'s site directory; the one
  place a site's private key is read (:func:`~fedskill.deploy.site.load_site`).
- :mod:`fedskill.deploy.roster`: the roster the coordinator builds from the sites' public
  entries, and the checks a site makes before trusting it.
- :mod:`fedskill.deploy.inputs`: the input vector a site contributes to an instance, and
  a whole federation's site directories and roster on one machine (tests, benchmarks).
- :mod:`fedskill.deploy.secagg_app`: the ServerApp and ClientApp of one secure
  aggregation instance (``privacy.secagg`` over Flower's Message API); ``app/`` is its
  Flower app directory.
- :mod:`fedskill.deploy.local`: a whole federation on one machine, a SuperLink and one
  SuperNode per site as subprocesses.

``docs/deployment.md`` describes them for the people who run a site.
"""
