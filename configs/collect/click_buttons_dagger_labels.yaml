# Random-policy rollouts of ClickButtons-v1 labelled by the scripted expert at every visited state.
task: ClickButtons-v1
episodes: 20
out: data/click_buttons_labels
workers: 2
policy: random
expert_labels: true
seed: 1
