# Warp's kernel cache across GPU lease calls, for the tools/*_call.sh scripts to source: a fresh
# machine compiles a 4096-world build in ~70 s, ~12 s with the cache carried in.
#   restore_kernel_cache       unpack runs/gpu/kernel-cache.tar.xz (if carried) into Warp's cache
#                              folder, and set kernel_cache_dir to that folder
#   pack_kernel_cache OUT      write the cache as OUT/kernel-cache.tar.xz, for the next fresh machine

restore_kernel_cache() {
  kernel_cache_dir=$(python3 -c "import warp as wp; wp.config.quiet = True; wp.init(); print(wp.config.kernel_cache_dir)" |
    tail -n 1)
  mkdir -p "$kernel_cache_dir"
  if [ -f runs/gpu/kernel-cache.tar.xz ]; then tar -C "$kernel_cache_dir" -xJf runs/gpu/kernel-cache.tar.xz; fi
}

pack_kernel_cache() {
  tar -C "$kernel_cache_dir" -cf - . | xz -T0 -6 >"$1/kernel-cache.tar.xz" && ls -la "$1/kernel-cache.tar.xz"
}
