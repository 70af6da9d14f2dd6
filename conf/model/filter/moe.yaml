# @package model.net
# MoE frequency filter over the embedded history (paper section III-B)
filter: moe
