# @package model.net
# Temporal (TSAM) and spatial (SSAM) attention mode; set either alone with
# model.net.temporal_attention=... or model.net.spatial_attention=...
temporal_attention: weighted
spatial_attention: weighted
