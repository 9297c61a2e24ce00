"""The built-in object meshes (STL, millimetres), shipped as the package data of ``texterity_jax.assets``.

``pyproject.toml`` maps this folder to the package ``texterity_jax.assets``; ``texterity_jax.objects``
finds the files through ``importlib.resources``. ``make_assets.py`` regenerates them.
"""
