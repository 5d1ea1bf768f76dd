//! Big iron (issue 29): trucks, tractors, steel boats swung as `compassd swing` runs it, on the truth model.
//!
//! For each case (stops, road slope), the vehicles of seeds `--from`..=`--to` (hard iron 20-60 µT in a random
//! direction, symmetric soft iron up to ±10 %): how many the installation pipeline accepts, and the level
//! heading RMS every 15° against the oracle's (the true installation on the same bench calibration).
//!
//! `cargo run --release -p compassd-model --example big_iron [-- --from 201 --to 210]`

use compassd_truth::iron::{big_iron_swing, BigIron};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str, default: u64| -> u64 {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let (from, to) = (arg("--from", 201), arg("--to", 210));
    println!(
        "big iron, seeds {from}-{to}: hard iron 20-60 µT, soft iron ±10 %; level heading every 15°\n\
         {:<22} {:>9} {:>15} {:>15} {:>13} {:>15}",
        "case", "accepted", "RMS median", "RMS worst", "oracle median", "worst ratio"
    );
    for (stops, slope_deg) in [(20, 3.0), (20, 0.0), (20, 6.0), (40, 3.0), (12, 3.0)] {
        let draw = BigIron {
            stops,
            slope_deg,
            ..BigIron::truck()
        };
        let (mut accepted, mut n) = (0, 0);
        let (mut ours, mut oracle, mut worst_excess) = (Vec::new(), Vec::new(), f64::NEG_INFINITY);
        let mut refusals = Vec::new();
        for seed in from..=to {
            let Some(s) = big_iron_swing(seed, &draw) else {
                continue;
            };
            n += 1;
            if s.accepted {
                accepted += 1;
                ours.push(s.rms_deg);
                oracle.push(s.oracle_rms_deg);
                // How far from the target 1.5× oracle + 0.05°, as a ratio of the target.
                worst_excess = worst_excess.max(s.rms_deg / (1.5 * s.oracle_rms_deg + 0.05));
            } else {
                refusals.push(format!("seed {seed}: {}", s.refused));
            }
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let worst = ours.iter().copied().fold(f64::NAN, f64::max);
        println!(
            "{:<22} {:>9} {:>14.3}° {:>14.3}° {:>12.3}° {:>15.2}",
            format!("{stops} stops, ±{slope_deg}°"),
            format!("{accepted}/{n}"),
            median(&mut ours),
            worst,
            median(&mut oracle),
            worst_excess
        );
        for r in refusals {
            println!("    refused {r}");
        }
    }
    println!("(worst ratio: the largest RMS / (1.5 × oracle + 0.05°) over the accepted vehicles; ≤ 1 meets it)");
}
