# Ablation rows of `nativemem pipeline --variant NAME` (paper Table 4): each changes stages 1-2 only and shares
# the demos, cache and stage 0 of the plain run; its stages live in out/variants/<name>/. "memory-free VLA"
# needs no variant: it is the stage 0 model itself. A stage's overrides (key 1 or 2) come after the preset's.
nativemem: {}
no-stage1: {skip_stage1: true}                     # mean-pooled encoder features as memory
unfrozen-vla: {1: [stage.train_vla=true]}          # the VLA trains along in stage 1
sparse-0.5hz: {1: [memory.update_every=40], 2: [memory.update_every=40]}  # 20 Hz control / 40
# short horizons: no pinned first frame, memory = the last N seconds at the preset's memory rate
short-2s: {horizon_s: 2}
short-4s: {horizon_s: 4}
short-6s: {horizon_s: 6}
