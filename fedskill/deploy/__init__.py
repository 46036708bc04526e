"""Running sites apart: each site's own directory and identity, and the roster of their public keys.

- :mod:`fedskill.deploy.site`: ``fedskill-secure site init``'s site directory.
- :mod:`fedskill.deploy.roster`: the roster the coordinator builds from the sites' public
  entries, and the checks a site makes before trusting it.

``docs/deployment.md`` describes both for the people who run a site.
"""
