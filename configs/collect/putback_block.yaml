# nativemem collect --config configs/collect/putback_block.yaml   (flags override these keys)
task: PutBackBlock-v1
episodes: 100
out: data/putback_block
workers: 2
policy: expert
seed: 0
obs_mode: rgb
image_size: 64
image_format: png
task_kwargs: {}
