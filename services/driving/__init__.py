"""Pure driving rules and the lane model, shared by NPC traffic, the expert
and the arbiter's safety controllers (DESIGN §2).

Only numpy and ``schemas`` are imported here: no bus, no world, no pymunk,
no image library, so any process can drive on the map it got from
``sim/map``.
"""
