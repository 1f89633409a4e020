//! `report.html`: one self-contained page per report (DESIGN.md §11 "Report"): the figures
//! embedded as `data:` URIs (the page opens alone, mailed or copied), the exposures' table with
//! status and QC flags, and the failed and skipped exposures with the manifest's reasons. Plain
//! HTML5 and a little CSS: no script, nothing fetched.

use base64::Engine;

/// One row of the page's exposure table.
#[derive(Debug, Clone, PartialEq)]
pub struct ExposureRow {
    /// Night.
    pub night: String,
    /// Identity.
    pub exposure_id: String,
    /// Target name.
    pub target: String,
    /// `UT`/`AT`.
    pub telescope: String,
    /// Frame rate (Hz).
    pub rate_hz: f64,
    /// K magnitude (NaN unknown).
    pub kmag: f64,
    /// `done`, `skipped`, `failed`.
    pub status: String,
    /// Mean tracking ratio (NaN when not replayed).
    pub tracking_ratio: f64,
    /// Fringe jumps over the six baselines.
    pub fringe_jumps: i64,
    /// Exposure residual (nm, mean over baselines; NaN when not replayed).
    pub residual_nm: f64,
    /// QC flags (`tracking<80%`, `jumps`), empty when none.
    pub qc: Vec<String>,
    /// The manifest's message (why skipped or failed).
    pub message: String,
}

/// A figure of the page.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// Caption.
    pub caption: String,
    /// The PNG file's name in the report folder (the page also embeds its bytes).
    pub file: String,
    /// PNG bytes.
    pub png: Vec<u8>,
}

/// Escapes text for HTML content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn num(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "–".into()
    }
}

/// The page: a title, what the report covers (`summary_lines`), the figures, the exposures'
/// table and the failed/skipped exposures.
pub fn page(
    title: &str,
    summary_lines: &[String],
    figures: &[Figure],
    rows: &[ExposureRow],
) -> String {
    let mut h = String::new();
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    h.push_str(&format!("<title>{}</title>\n", escape(title)));
    h.push_str(
        "<style>\nbody{font-family:sans-serif;margin:2em;max-width:1200px}\n\
         table{border-collapse:collapse;font-size:90%}\n\
         th,td{border:1px solid #ccc;padding:2px 6px;text-align:right}\n\
         td.t{text-align:left}\ntr.failed{background:#fdd}\ntr.skipped{background:#eee}\n\
         tr.flag{background:#ffd}\nfigure{margin:1em 0}\nimg{max-width:100%}\n</style>\n",
    );
    h.push_str("</head>\n<body>\n");
    h.push_str(&format!("<h1>{}</h1>\n<ul>\n", escape(title)));
    for l in summary_lines {
        h.push_str(&format!("<li>{}</li>\n", escape(l)));
    }
    h.push_str("</ul>\n<h2>Figures</h2>\n");
    for f in figures {
        let b64 = base64::engine::general_purpose::STANDARD.encode(&f.png);
        h.push_str(&format!(
            "<figure>\n<img src=\"data:image/png;base64,{b64}\" alt=\"{}\">\n<figcaption>{} \
             (<code>{}</code>)</figcaption>\n</figure>\n",
            escape(&f.caption),
            escape(&f.caption),
            escape(&f.file)
        ));
    }
    h.push_str("<h2>Exposures</h2>\n<table>\n<thead><tr><th>night</th><th>exposure</th>\
                <th>target</th><th>tel.</th><th>rate (Hz)</th><th>K</th><th>status</th>\
                <th>tracking (%)</th><th>jumps</th><th>residual (nm)</th><th>QC</th></tr></thead>\n<tbody>\n");
    for r in rows {
        let class = match r.status.as_str() {
            "failed" => " class=\"failed\"",
            "skipped" => " class=\"skipped\"",
            _ if !r.qc.is_empty() => " class=\"flag\"",
            _ => "",
        };
        h.push_str(&format!(
            "<tr{class}><td class=\"t\">{}</td><td class=\"t\">{}</td><td class=\"t\">{}</td>\
             <td class=\"t\">{}</td><td>{}</td><td>{}</td><td class=\"t\">{}</td><td>{}</td>\
             <td>{}</td><td>{}</td><td class=\"t\">{}</td></tr>\n",
            escape(&r.night),
            escape(&r.exposure_id),
            escape(&r.target),
            escape(&r.telescope),
            num(r.rate_hz, 0),
            num(r.kmag, 2),
            escape(&r.status),
            num(100.0 * r.tracking_ratio, 1),
            r.fringe_jumps,
            num(r.residual_nm, 1),
            escape(&r.qc.join(", ")),
        ));
    }
    h.push_str("</tbody>\n</table>\n");
    let problems: Vec<&ExposureRow> = rows.iter().filter(|r| r.status != "done").collect();
    h.push_str("<h2>Failed and skipped exposures</h2>\n");
    if problems.is_empty() {
        h.push_str("<p>None.</p>\n");
    } else {
        h.push_str("<table>\n<thead><tr><th>night</th><th>exposure</th><th>status</th><th>reason</th></tr></thead>\n<tbody>\n");
        for r in problems {
            h.push_str(&format!(
                "<tr class=\"{}\"><td class=\"t\">{}</td><td class=\"t\">{}</td><td class=\"t\">{}</td><td class=\"t\">{}</td></tr>\n",
                escape(&r.status),
                escape(&r.night),
                escape(&r.exposure_id),
                escape(&r.status),
                escape(&r.message)
            ));
        }
        h.push_str("</tbody>\n</table>\n");
    }
    h.push_str("</body>\n</html>\n");
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_and_embeds() {
        assert_eq!(
            escape("<a href='x'>&\"</a>"),
            "&lt;a href=&#39;x&#39;&gt;&amp;&quot;&lt;/a&gt;"
        );
        let row = ExposureRow {
            night: "2026-12-13".into(),
            exposure_id: "GRAVI.x".into(),
            target: "A<B".into(),
            telescope: "AT".into(),
            rate_hz: 909.0,
            kmag: f64::NAN,
            status: "failed".into(),
            tracking_ratio: f64::NAN,
            fringe_jumps: 0,
            residual_nm: f64::NAN,
            qc: vec![],
            message: "truncated".into(),
        };
        let fig = Figure {
            caption: "c".into(),
            file: "f.png".into(),
            png: vec![0x89, b'P', b'N', b'G'],
        };
        let p = page("T", &["one".into()], &[fig], &[row]);
        assert!(p.contains("data:image/png;base64,iVBORw=="));
        assert!(p.contains("A&lt;B") && !p.contains("A<B"));
        assert!(p.contains("<tr class=\"failed\"><td class=\"t\">2026-12-13</td>"));
        assert!(p.ends_with("</html>\n"));
    }
}
