"""The domain stages of poking-based perception, one module (or small package) per stage.

The engine imports only the modules here that declare a ``Stage(...)`` at their top level.
Keep heavy imports (torch, open3d, pybullet) inside ``run()`` or in shared helper modules
imported from it, so that ``poke status`` and a no-op ``poke run`` start in a blink.
"""
