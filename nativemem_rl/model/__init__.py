"""The policy: NativeMemConfig, the vision encoder and transformer blocks, the action heads, the
vocabulary, the memory tokenizer, NativeMemPolicy and its safetensors checkpoints."""
