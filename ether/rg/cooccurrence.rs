//! The paper's semantic co-occurrence analysis (§3.3 and appendix): for each
//! goal (colour × shape, colour-only, shape-only: 27 goals), histograms of
//! the colours and shapes of the objects visible in the agent's view (cells
//! with object id > 3 of the symbolic view, as §8) over whole trajectories
//! (every successor frame), under the expert or a random policy; and the
//! summary: in how many goals the goal's colour (shape) is the most
//! observed colour (shape). `ether cooccurrence` writes a CSV, one SVG bar
//! chart per goal, and prints the summary line.

use crate::env::cli::Policy;
use crate::env::view::VIEW_BYTES;
use crate::env::world::{Color, Kind};
use crate::env::Description;
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Per-goal counts: colours in `Color::ALL` order, shapes in `Kind::PICKABLE` order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Histogram {
    pub colours: [u64; 6],
    pub shapes: [u64; 3],
    pub frames: u64,
}

/// Goal key: (colour, shape), either may be absent.
pub type Goal = (Option<Color>, Option<Kind>);

/// A printable goal name (`red ball`, `red object`, `ball`).
pub fn goal_name(g: &Goal) -> String {
    match g {
        (Some(c), Some(k)) => format!("{} {}", c.name(), k.name()),
        (Some(c), None) => format!("{} object", c.name()),
        (None, Some(k)) => k.name().to_string(),
        (None, None) => "object".to_string(),
    }
}

/// Histograms of every goal seen.
#[derive(Clone, Debug, Default)]
pub struct Cooccurrence {
    pub goals: BTreeMap<(Option<u8>, Option<u8>), (Goal, Histogram)>,
}

impl Cooccurrence {
    /// Count the visible objects of one frame for the episode's goal.
    pub fn add(&mut self, desc: &Description, view: &[u8; VIEW_BYTES]) {
        let key = (desc.color.map(|c| c.idx()), desc.kind.map(|k| k.idx()));
        let (_, h) = self
            .goals
            .entry(key)
            .or_insert(((desc.color, desc.kind), Histogram::default()));
        h.frames += 1;
        for c in view.chunks_exact(3).filter(|c| c[0] > 3) {
            if let (Some(k), Some(col)) = (Kind::from_idx(c[0]), Color::from_idx(c[1])) {
                if let Some(i) = Color::ALL.iter().position(|&x| x == col) {
                    h.colours[i] += 1;
                }
                if let Some(i) = Kind::PICKABLE.iter().position(|&x| x == k) {
                    h.shapes[i] += 1;
                }
            }
        }
    }

    /// (goals with a colour whose colour is the most observed, goals with a
    /// colour, same for shapes). Ties count as most observed.
    pub fn summary(&self) -> (usize, usize, usize, usize) {
        let (mut ch, mut cn, mut sh, mut sn) = (0, 0, 0, 0);
        for ((c, k), h) in self.goals.values() {
            if let Some(c) = c {
                cn += 1;
                let i = Color::ALL.iter().position(|x| x == c).expect("a colour");
                ch += usize::from(h.colours[i] == *h.colours.iter().max().expect("6 colours"));
            }
            if let Some(k) = k {
                sn += 1;
                let i = Kind::PICKABLE.iter().position(|x| x == k).expect("a shape");
                sh += usize::from(h.shapes[i] == *h.shapes.iter().max().expect("3 shapes"));
            }
        }
        (ch, cn, sh, sn)
    }

    /// `policy,goal,frames,attribute,value,count` rows.
    pub fn csv(&self, policy: &str) -> String {
        let mut s = String::from("policy,goal,frames,attribute,value,count\n");
        for (g, h) in self.goals.values() {
            let name = goal_name(g);
            for (c, n) in Color::ALL.iter().zip(h.colours) {
                let _ = writeln!(s, "{policy},{name},{},colour,{},{n}", h.frames, c.name());
            }
            for (k, n) in Kind::PICKABLE.iter().zip(h.shapes) {
                let _ = writeln!(s, "{policy},{name},{},shape,{},{n}", h.frames, k.name());
            }
        }
        s
    }
}

/// A bar chart of one goal's histogram (the goal's own colour / shape in black).
pub fn bar_chart_svg(title: &str, goal: &Goal, h: &Histogram) -> String {
    let (w, ht, pad) = (560.0, 300.0, 40.0);
    let bars: Vec<(String, u64, bool, String)> = Color::ALL
        .iter()
        .zip(h.colours)
        .map(|(c, n)| {
            let [r, g, b] = c.rgb();
            (
                c.name().to_string(),
                n,
                goal.0 == Some(*c),
                format!("rgb({r},{g},{b})"),
            )
        })
        .chain(Kind::PICKABLE.iter().zip(h.shapes).map(|(k, n)| {
            (
                k.name().to_string(),
                n,
                goal.1 == Some(*k),
                "#888".to_string(),
            )
        }))
        .collect();
    let max = bars.iter().map(|b| b.1).max().unwrap_or(0).max(1) as f64;
    let bw = (w - 2.0 * pad) / bars.len() as f64;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{ht}\" font-family=\"sans-serif\" font-size=\"12\">\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\
         <text x=\"{}\" y=\"20\" text-anchor=\"middle\" font-size=\"14\">{title}</text>",
        w / 2.0
    );
    for (i, (name, n, own, fill)) in bars.iter().enumerate() {
        let bh = (ht - 3.0 * pad) * *n as f64 / max;
        let x = pad + i as f64 * bw + 4.0;
        let y = ht - 1.5 * pad - bh;
        let stroke = if *own {
            "black\" stroke-width=\"3"
        } else {
            "none"
        };
        let _ = write!(
            s,
            "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"{fill}\" stroke=\"{stroke}\"/>\
             <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{name}</text>\
             <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{n}</text>",
            bw - 8.0,
            x + (bw - 8.0) / 2.0,
            ht - pad,
            x + (bw - 8.0) / 2.0,
            y - 4.0
        );
    }
    s.push_str("</svg>\n");
    s
}

/// The policy's name in file names and the summary.
pub fn policy_name(p: Policy) -> &'static str {
    match p {
        Policy::Expert => "expert",
        Policy::Random => "random",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(objs: &[(Kind, Color)]) -> [u8; VIEW_BYTES] {
        let mut v = [0u8; VIEW_BYTES];
        v[0] = 2; // a wall: not counted
        for (i, (k, c)) in objs.iter().enumerate() {
            v[(i + 3) * 3] = k.idx();
            v[(i + 3) * 3 + 1] = c.idx();
        }
        v
    }

    #[test]
    fn histograms_and_summary_by_hand() {
        let mut co = Cooccurrence::default();
        let red_ball = Description {
            kind: Some(Kind::Ball),
            color: Some(Color::Red),
        };
        let key = Description {
            kind: Some(Kind::Key),
            color: None,
        };
        co.add(
            &red_ball,
            &view(&[(Kind::Ball, Color::Red), (Kind::Key, Color::Blue)]),
        );
        co.add(&red_ball, &view(&[(Kind::Box, Color::Red)]));
        co.add(
            &key,
            &view(&[(Kind::Ball, Color::Green), (Kind::Ball, Color::Red)]),
        );
        let (_, h) = &co.goals[&(Some(Color::Red.idx()), Some(Kind::Ball.idx()))];
        assert_eq!(h.frames, 2);
        assert_eq!(h.colours, [2, 0, 1, 0, 0, 0]);
        assert_eq!(h.shapes, [1, 1, 1]);
        // red ball: red most observed (yes), ball tied for most (yes);
        // key: shape key not seen (no)
        assert_eq!(co.summary(), (1, 1, 1, 2));
        let csv = co.csv("expert");
        assert!(csv.contains("expert,red ball,2,colour,red,2\n"));
        assert!(csv.contains("expert,key,1,shape,ball,2\n"));
        assert!(bar_chart_svg("t", &(Some(Color::Red), None), h).starts_with("<svg"));
    }
}
