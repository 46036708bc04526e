"""Running sites apart: each site's own directory and identity, the roster of their public
keys, and one secure aggregation instance, or a whole training run, with the server and
every site as separate processes on Flower's deployment runtime.

- :mod:`fedskill.deploy.site_identity`: ``fedskill-secure site init``'s site directory; the one
  place a site's private key is read (:func:`~fedskill.deploy.site_identity.load_site`).
- :mod:`fedskill.deploy.roster`: the roster the coordinator builds from the sites' public
  entries, and the checks a site makes before trusting it.
- :mod:`fedskill.deploy.inputs`: the input vector a site contributes to an instance, and
  a whole federation's site directories and roster on one machine (tests, benchmarks).
- :mod:`fedskill.deploy.secagg_app`: the ServerApp and ClientApp of one secure
  aggregation instance (``privacy.secagg`` over Flower's Message API); ``app/`` is its
  Flower app directory.
- :mod:`fedskill.deploy.local`: a whole federation on one machine, a SuperLink and one
  SuperNode per site as subprocesses.
- :mod:`fedskill.deploy.train_app` and :mod:`fedskill.deploy.training`: FedSkill training
  over the same runtime (``train --engine flower``); ``train_app_dir/`` is its Flower app
  directory; :mod:`fedskill.deploy.site_data` is a site's data in its directory, and
  :mod:`fedskill.deploy.launch` lays out and runs a whole training federation on one
  machine.

``docs/deployment.md`` describes them for the people who run a site.
"""
