# bench method overrides (issue 37's ablation, on top of abl37-prior): the field's depths that no photo can
# judge dropped, as the defaults do without masks: the field's own depths as the held-out evidence sees them.
depth:
  unjudged_depths: drop
