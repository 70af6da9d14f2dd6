# @package model.net
# w/o frequency filter: identity on the same embedding (Table 4)
filter: none
