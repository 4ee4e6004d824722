# Wall time per phase of a script: `phase NAME` ends the running phase (printing its seconds) and
# starts NAME; `phase` alone ends the last one. Lines go to stderr and, when BLOODSCAN_PHASE_LOG
# names a file, are appended there, so .ci/run and scripts/test add up to one table.
phase() {
    local now=$SECONDS
    if [ -n "${_phase_name:-}" ]; then
        local line
        line="$(printf 'phase %-34s %6d s' "$_phase_name" $((now - _phase_t0)))"
        echo "$line" >&2
        if [ -n "${BLOODSCAN_PHASE_LOG:-}" ]; then echo "$line" >>"$BLOODSCAN_PHASE_LOG"; fi
    fi
    _phase_name="${1:-}"
    _phase_t0=$now
}
