"""The run configuration, in one place (bottom to top of the import layers):

* ``errors``  -- :class:`ConfigError` and its kinds (imports nothing: every layer raises them);
* ``loader``  -- the one ``--config=FILE.py[:args] --config.a.b=value`` loader of every command line and test;
* ``base``    -- :func:`base_config`, the defaults every ``configs/*.py`` starts from;
* ``saved``   -- a checkpoint's saved config laid over the base, and the resume diff;
* ``typed``   -- the bridge from the ml_collections config to ``WAMConfig`` / ``DataConfig``.
"""
