//! Working memory: what one item's forward needs (the batcher's cost) and
//! how much a batch may use (`--max-batch-memory`, by default a share of the
//! memory the machine has left once the model is loaded).
//!
//! The estimate is linear in an item's length because attention never holds
//! more than a fixed score budget ([`crate::models::attention`]): per
//! position, a layer's working tensors (norms, projections, rotated and
//! repeated keys, the MLP's gate and up branches), the hidden states the
//! request keeps, and for generation the KV cache; plus, once per item, the
//! attention workspace its scores can reach.

/// Bytes of `f32` scores one attention pass or tile may hold (64 MiB;
/// [`crate::models::attention`] keeps to it). A pass holds
/// about three tensors of that size at once (scores, their exponentials or
/// softmax, and the probabilities in the compute dtype), so attention's
/// working memory stays under [`ATTENTION_WORKSPACE_BYTES`].
pub const SCORE_BUDGET_BYTES: usize = 64 << 20;

/// Upper bound of the memory one attention call works in beyond its inputs
/// and output, for the batcher's memory estimate.
pub const ATTENTION_WORKSPACE_BYTES: usize = 3 * SCORE_BUDGET_BYTES;

/// Width-sized `f32` tensors a layer holds per position at its peak (about
/// 14 of the hidden width and 4 of an MLP about 4.5 times wider, rounded up;
/// a vision tower's patches per language position are covered by the same
/// margin).
const WORKING_WIDTHS: usize = 32;

/// The share of the available memory a batch may use by default, leaving
/// the rest for queued inputs, decoding and the allocator's slack.
const DEFAULT_SHARE: f64 = 0.5;

/// Estimated peak bytes of one item's forward beyond the weights:
/// `positions` (prompt, image tokens and answer) at hidden width `width`,
/// keeping `kept` hidden states, with a KV cache over `cached_layers` layers
/// when it generates (0 otherwise), scores over `heads` heads.
pub fn item_bytes(
    positions: usize,
    width: usize,
    kept: usize,
    cached_layers: usize,
    heads: usize,
) -> usize {
    let per_position = width
        .saturating_mul(4)
        .saturating_mul(WORKING_WIDTHS + kept + 2 * cached_layers);
    // A pass's scores in full (three f32 copies) until they reach the
    // workspace; past it attention runs in tiles.
    let scores = heads
        .max(1)
        .saturating_mul(positions)
        .saturating_mul(positions)
        .saturating_mul(12)
        .min(ATTENTION_WORKSPACE_BYTES);
    positions
        .saturating_mul(per_position)
        .saturating_add(scores)
}

/// Bytes the machine can still give this process: the smaller of
/// `MemAvailable` and the cgroup's limit less its usage (v2, then v1).
pub fn available_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok();
    let host = meminfo.as_deref().and_then(mem_available);
    let cgroup = cgroup_headroom();
    match (host, cgroup) {
        (Some(h), Some(c)) => Some(h.min(c)),
        (h, c) => h.or(c),
    }
}

/// `--max-batch-memory`'s default: half of [`available_bytes`] measured
/// after the model is loaded, or 4 GiB where that cannot be read.
pub fn default_budget() -> usize {
    available_bytes().map_or(4 << 30, |b| (b as f64 * DEFAULT_SHARE) as usize)
}

/// `MemAvailable` of a `/proc/meminfo` text, in bytes.
fn mem_available(meminfo: &str) -> Option<u64> {
    meminfo.lines().find_map(|line| {
        let kb = line
            .strip_prefix("MemAvailable:")?
            .trim()
            .strip_suffix("kB")?;
        kb.trim().parse::<u64>().ok().map(|kb| kb * 1024)
    })
}

fn cgroup_headroom() -> Option<u64> {
    let read = |path: &str| {
        std::fs::read_to_string(path)
            .ok()
            .and_then(|s| s.trim().parse::<u64>().ok())
    };
    let pairs = [
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ];
    // "max" (v2) does not parse and means no limit; v1 writes a huge one.
    pairs.iter().find_map(|(limit, usage)| {
        let limit = read(limit).filter(|&l| l < 1 << 60)?;
        Some(limit.saturating_sub(read(usage).unwrap_or(0)))
    })
}

/// A byte count as written on the command line: digits with an optional
/// `K`, `M`, `G` or `T` suffix (powers of 1024, `B`/`iB` optional).
pub fn parse_bytes(s: &str) -> Result<usize, String> {
    let t = s.trim();
    let t = t
        .strip_suffix("iB")
        .or_else(|| t.strip_suffix('B'))
        .unwrap_or(t);
    let (digits, shift) = match t.chars().last().map(|c| c.to_ascii_uppercase()) {
        Some('K') => (&t[..t.len() - 1], 10),
        Some('M') => (&t[..t.len() - 1], 20),
        Some('G') => (&t[..t.len() - 1], 30),
        Some('T') => (&t[..t.len() - 1], 40),
        _ => (t, 0),
    };
    let n: usize = digits
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: expected a byte count such as 8G, 512M or 1073741824"))?;
    n.checked_mul(1usize << shift)
        .filter(|&b| b > 0)
        .ok_or_else(|| format!("`{s}`: expected a positive byte count that fits in memory"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_parse_with_binary_suffixes() {
        assert_eq!(parse_bytes("1024"), Ok(1024));
        assert_eq!(parse_bytes("512M"), Ok(512 << 20));
        assert_eq!(parse_bytes("8GiB"), Ok(8 << 30));
        assert_eq!(parse_bytes("2g"), Ok(2 << 30));
        assert!(parse_bytes("0").is_err());
        assert!(parse_bytes("lots").is_err());
    }

    #[test]
    fn mem_available_is_read_in_bytes() {
        let text = "MemTotal:       16000000 kB\nMemFree:  100 kB\nMemAvailable:    8000000 kB\n";
        assert_eq!(mem_available(text), Some(8_000_000 * 1024));
        assert_eq!(mem_available("MemTotal: 1 kB\n"), None);
    }

    #[test]
    fn estimates_grow_linearly_once_attention_is_tiled() {
        let small = item_bytes(100, 64, 1, 0, 4);
        assert!(small > 100 * 64 * 4 * WORKING_WIDTHS);
        // Long enough that whole scores would exceed the workspace: the
        // estimate doubles with the length (plus the fixed workspace), not
        // quadruples.
        let a = item_bytes(40_000, 64, 1, 0, 4) - ATTENTION_WORKSPACE_BYTES;
        let b = item_bytes(80_000, 64, 1, 0, 4) - ATTENTION_WORKSPACE_BYTES;
        assert_eq!(b, 2 * a);
        assert!(item_bytes(100, 64, 1, 8, 4) > small, "a KV cache costs");
    }
}
