# Where data, caches and logs live: under the directory you launch from (the repository for the
# README's commands) unless MFP_ROOT or an override says otherwise, e.g.
# `paths.cache_dir=/scratch/mfp-cache` or `paths.log_dir=/results/mfp`.
root_dir: ${oc.env:MFP_ROOT,.}
data_dir: ${paths.root_dir}/data
cache_dir: ${paths.data_dir}/cache
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}   # this run (or multirun job) directory
