"""The learning layer: what every learner is made of.

``networks`` (the actor and twin critic, App. B.3), ``residual`` (the squash and bound of Delta a), ``reward``
(Eq. 13), ``replay`` (the ring buffer), ``sac`` (the losses and the update, App. B.2), ``act`` (one frozen EFN
decision), ``controllers`` (frozen controllers for collected episodes) and ``sharding`` (devices and bank
placement). Nothing here names a learner: what a learner's networks read comes from its inputs
(``config.method.inputs``), and a learner that brings its own network part passes it in (``networks.Context``).
"""
