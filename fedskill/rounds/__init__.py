"""The round core: one federation, written once, for every engine.

One object per party owns its state and every side effect of a round:

- ``server.FederationServer``: W^g, the centroids P^g, its ledger entries, its view and its
  checkpoint;
- ``site.FederationSite``: a site's data, model, prototypes, DP accountant, its ledger
  entries, checkpoints, training curves, projection and metrics;

and ``algorithm.run_round`` is one round of the paper's Algorithm 1 over the server's
stage methods and a ``Sites`` channel. An engine is only a transport for that channel:
the simulation (``fedskill.train``) calls each site in this process, the Flower engine
(``fedskill.deploy.training``) turns each call into messages. Between a site's stages,
its round in progress is in its own directory (``pending``), the same in both engines.
"""
