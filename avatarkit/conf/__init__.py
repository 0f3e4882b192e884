"""The Hydra configs of every command.

Importing this package stores the components' ``Config`` dataclasses as config nodes
(:mod:`avatarkit.conf.store`), so that whatever composes these configs (the commands, the
compose API in tests) finds the defaults the YAML files build on.
"""

from avatarkit.conf.store import register

register()
