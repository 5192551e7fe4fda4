//! Sizes in bytes as a command line or a Kubernetes pod's `resources.limits.memory` writes them: `600M` and `1G`
//! are decimal (10⁶, 10⁹), `600Mi` and `1Gi` (or `MiB`, `GiB`) binary; a plain number is bytes.

/// `text` as bytes.
pub fn parse_size(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (number, unit) = t.split_at(split);
    let value: f64 =
        number.parse().map_err(|_| format!("`{text}`: expected a size such as 600M, 4Gi or 1073741824"))?;
    let scale: u64 = match unit.trim() {
        "" | "B" => 1,
        "k" | "K" | "kB" | "KB" => 1_000,
        "M" | "MB" => 1_000_000,
        "G" | "GB" => 1_000_000_000,
        "T" | "TB" => 1_000_000_000_000,
        "Ki" | "KiB" => 1 << 10,
        "Mi" | "MiB" => 1 << 20,
        "Gi" | "GiB" => 1 << 30,
        "Ti" | "TiB" => 1 << 40,
        other => return Err(format!("`{text}`: unknown unit `{other}` (use k, M, G, T or Ki, Mi, Gi, Ti)")),
    };
    let bytes = value * scale as f64;
    if !(bytes.is_finite() && bytes >= 1.0 && bytes < u64::MAX as f64) {
        return Err(format!("`{text}`: not a size this machine can have"));
    }
    Ok(bytes as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_binary_and_plain_sizes() {
        assert_eq!(parse_size("600M"), Ok(600_000_000));
        assert_eq!(parse_size("1G"), Ok(1_000_000_000));
        assert_eq!(parse_size("4Gi"), Ok(4 << 30));
        assert_eq!(parse_size("512MiB"), Ok(512 << 20));
        assert_eq!(parse_size("1.5Gi"), Ok(3 << 29));
        assert_eq!(parse_size("1073741824"), Ok(1 << 30));
        for bad in ["", "M", "-1G", "1Q", "0", "1e400", "NaNM"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
    }
}
