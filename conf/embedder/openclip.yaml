# The host's CLIP model: compares reference labels with the map's clip_ft directly.
# Local weights only: set checkpoint=/path/to/open_clip_pytorch_model.bin.
_target_: conceptgraphs_refobj.embed.openclip.OpenClipEmbedder
model_name: ViT-H-14
pretrained: laion2b_s32b_b79k
checkpoint: null
prompt: "an image of {}"
device: cpu
