//! The scenarios of the virtual camera, after the paper's figures: which lights shine on the
//! scene, with what spectrum, from where, and how bright over time; which emitters (flames,
//! lamps, sky, moon) are in view; who walks through.
//!
//! Luminance is given as the photopic luminance, cd/m^2, of a perfect white diffuser at the
//! brightest point of each light ("white luminance"). The chart's white board reflects 85% and
//! the ColorChecker's white patch about 90%, so the brightest surfaces are a little below it.
//! Coordinates are in units of the frame height H (x from 0 to the aspect ratio A = W/H,
//! y from 0 at the top to 1 at the bottom).

use mesopic_calibration::spectra::{planck_radiance, Curve};
use mesopic_calibration::Spectra;

/// A light's spectrum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Illuminant {
    /// CIE D65 (daylight).
    D65,
    /// CIE illuminant A (tungsten, 2856 K).
    A,
    /// A black body at this temperature, kelvin.
    Planck(f64),
}

impl Illuminant {
    /// Parses `d65`, `a`, `planck:T`, `T` or `TK` (kelvin, 500 to 25000).
    pub fn parse(text: &str) -> Result<Illuminant, String> {
        let t = text.trim().to_ascii_lowercase();
        match t.as_str() {
            "d65" => return Ok(Illuminant::D65),
            "a" => return Ok(Illuminant::A),
            _ => {}
        }
        let k = t
            .strip_prefix("planck:")
            .unwrap_or(&t)
            .trim_end_matches('k')
            .parse::<f64>()
            .map_err(|_| {
                format!(
                    "illuminant {text:?}: expected d65, a, planck:T or a temperature like 4100K"
                )
            })?;
        // Below 500 K nothing visible is emitted; above 25000 K the spectrum no longer changes
        // in 400-700 nm.
        if !(500.0..=25000.0).contains(&k) {
            return Err(format!(
                "illuminant {text:?}: temperature {k} K is outside 500 to 25000 K"
            ));
        }
        Ok(Illuminant::Planck(k))
    }

    /// A short name, e.g. `D65`, `A`, `4100K`.
    pub fn name(&self) -> String {
        match self {
            Illuminant::D65 => "D65".into(),
            Illuminant::A => "A".into(),
            Illuminant::Planck(k) => format!("{k:.0}K"),
        }
    }

    /// The relative spectral radiance (any scale).
    pub fn spectrum(&self) -> Curve {
        let s = Spectra::builtin();
        match self {
            Illuminant::D65 => s.d65,
            Illuminant::A => s.illuminant_a,
            Illuminant::Planck(k) => planck_radiance(*k).expect("temperature validated"),
        }
    }
}

/// How a light's irradiance varies over the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Falloff {
    /// The same everywhere (sun, sky, moon).
    Uniform,
    /// A point source at (x, y): `1 / (1 + (d / radius)^2)`, 1 at the source.
    Point { x: f64, y: f64, radius: f64 },
    /// A point source in a room with an alcove: `Point`'s direct light, stopped beyond a
    /// vertical edge at `edge_x` (the alcove's jamb, between the source and the wall behind
    /// it; the shadow is on the side away from the source) across a linear penumbra
    /// `penumbra` wide, plus `bounce`, the light the room's walls reflect into the shadow,
    /// the same everywhere. `(1 - bounce) direct lit + bounce`, so still 1 at the source.
    Alcove {
        x: f64,
        y: f64,
        radius: f64,
        edge_x: f64,
        penumbra: f64,
        bounce: f64,
    },
}

impl Falloff {
    /// The relative irradiance at (x, y), at most 1.
    #[inline]
    pub fn at(&self, x: f64, y: f64) -> f64 {
        match *self {
            Falloff::Uniform => 1.0,
            Falloff::Point {
                x: cx,
                y: cy,
                radius,
            } => {
                let d2 = ((x - cx) * (x - cx) + (y - cy) * (y - cy)) / (radius * radius);
                1.0 / (1.0 + d2)
            }
            Falloff::Alcove {
                x: cx,
                y: cy,
                radius,
                edge_x,
                penumbra,
                bounce,
            } => {
                let direct = Falloff::Point {
                    x: cx,
                    y: cy,
                    radius,
                }
                .at(x, y);
                // Distance into the shadow, in penumbra widths from its middle.
                let into = (x - edge_x) * (edge_x - cx).signum() / penumbra.max(1e-9);
                let lit = (0.5 - into).clamp(0.0, 1.0);
                (1.0 - bounce) * direct * lit + bounce
            }
        }
    }
}

/// White luminance over time: keyframes (t seconds, cd/m^2), interpolated in log luminance
/// between positive values and linearly where one end is 0; two keyframes at the same time are
/// a step. Before the first keyframe the first value holds, after the last the last.
#[derive(Debug, Clone, PartialEq)]
pub struct Timeline(pub Vec<(f64, f64)>);

impl Timeline {
    /// A constant.
    pub fn constant(v: f64) -> Timeline {
        Timeline(vec![(0.0, v)])
    }

    /// The value at time `t`.
    pub fn at(&self, t: f64) -> f64 {
        let k = &self.0;
        if k.is_empty() {
            return 0.0;
        }
        if t < k[0].0 {
            return k[0].1;
        }
        // The last keyframe at or before t (a step's second keyframe wins at its time).
        let i = k.iter().rposition(|&(tk, _)| tk <= t).unwrap_or(0);
        if i + 1 >= k.len() {
            return k[i].1;
        }
        let ((t0, v0), (t1, v1)) = (k[i], k[i + 1]);
        let f = (t - t0) / (t1 - t0);
        if v0 == v1 {
            v0
        } else if v0 > 0.0 && v1 > 0.0 {
            (v0.ln() + f * (v1.ln() - v0.ln())).exp()
        } else {
            v0 + f * (v1 - v0)
        }
    }

    /// The largest value anywhere.
    pub fn max(&self) -> f64 {
        self.0.iter().fold(0.0f64, |m, &(_, v)| m.max(v))
    }
}

/// A shape in scene coordinates (units of H).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// An axis-aligned ellipse.
    Ellipse { cx: f64, cy: f64, rx: f64, ry: f64 },
    /// An axis-aligned rectangle.
    Rect { x0: f64, y0: f64, x1: f64, y1: f64 },
    /// A slanted bar from (x_top, y_top) to (x_bottom, y_bottom), `half_width` wide each side.
    Bar {
        x_top: f64,
        y_top: f64,
        x_bottom: f64,
        y_bottom: f64,
        half_width: f64,
    },
}

impl Shape {
    /// The horizontal extent of the shape on row `y`, if it crosses it.
    #[inline]
    pub fn span(&self, y: f64) -> Option<(f64, f64)> {
        match *self {
            Shape::Ellipse { cx, cy, rx, ry } => {
                let dy = (y - cy) / ry;
                (dy.abs() < 1.0).then(|| {
                    let h = rx * (1.0 - dy * dy).sqrt();
                    (cx - h, cx + h)
                })
            }
            Shape::Rect { x0, y0, x1, y1 } => (y >= y0 && y < y1).then_some((x0, x1)),
            Shape::Bar {
                x_top,
                y_top,
                x_bottom,
                y_bottom,
                half_width,
            } => (y >= y_top && y < y_bottom).then(|| {
                let f = (y - y_top) / (y_bottom - y_top);
                let x = x_top + f * (x_bottom - x_top);
                (x - half_width, x + half_width)
            }),
        }
    }

    /// Whether (x, y) is inside.
    #[inline]
    pub fn contains(&self, x: f64, y: f64) -> bool {
        self.span(y).is_some_and(|(a, b)| x >= a && x < b)
    }
}

/// A light on the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    /// Name (in the scene-truth channel).
    pub name: &'static str,
    /// Spectrum.
    pub illuminant: Illuminant,
    /// Spatial falloff.
    pub falloff: Falloff,
    /// White luminance over time, cd/m^2.
    pub timeline: Timeline,
}

/// Something in view that emits the spectrum of one of the lights (a flame, a lamp, the sky).
#[derive(Debug, Clone, PartialEq)]
pub struct Emitter {
    /// Where it is.
    pub shape: Shape,
    /// Index of the light whose spectrum and timeline it follows.
    pub light: usize,
    /// Its luminance as a multiple of that light's white luminance.
    pub relative_luminance: f64,
}

/// A person walking across the scene (the "people-like motion" of the moonlight scenario).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Walker {
    /// Horizontal position at t = 0, units of H.
    pub x0: f64,
    /// Speed, H per second (negative walks left).
    pub speed: f64,
    /// Height, units of H.
    pub height: f64,
    /// Ground line (feet), units of H from the top.
    pub ground: f64,
    /// Steps per second.
    pub cadence: f64,
    /// ColorChecker patch indices (0-based) of head, torso and legs.
    pub patches: [usize; 3],
}

/// Which scene the virtual camera films.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scenario {
    /// Figure 8: sunlight, then a candle-lit room for 40 minutes.
    DarkRoom,
    /// Figure 9: a dim room, then daylight with a bright sky.
    Balcony,
    /// Figure 1: two hours from sunset light to moonlight, with lamps turning on.
    Sunset,
    /// Figures 10-11: 4100 K moonlight with people walking by.
    Moonlight,
    /// A static chart at a chosen white luminance and illuminant.
    Chart {
        /// White luminance, cd/m^2.
        luminance_cd_m2: f64,
        /// The light.
        illuminant: Illuminant,
    },
}

/// Seconds of sunlight before the dark-room step.
pub const DARK_ROOM_STEP_S: f64 = 60.0;
/// White luminance next to the dark room's candle flame, cd/m^2 (issue 5: about 1 cd/m^2 on
/// the brightest surfaces).
pub const DARK_ROOM_CANDLE_WHITE: f64 = 1.2;
/// White luminance in the dark room's alcove, where the resolution chart hangs: 2.4e-4 cd/m^2,
/// so the chart's board (85%) is at 2e-4 cd/m^2, about white paper under a starlit sky. It
/// is the candle's light bounced twice (room walls, then the alcove's), 1/5000 of the white
/// next to the flame.
///
/// Why the chart is there. Figure 8: after 5 minutes in the room, when the cones have nearly
/// settled, only the brightest parts are visible; after 40, when the rods have too, "more
/// letters are visible". In model.md's reading, as `mesopic process` runs it on this scene
/// (thresholds from its telemetry):
/// - the cones fall from sunlight to their floor, the clamp 1e-4 cd/m^2 (this dark scene's
///   goal is below it), in about 7 minutes (2.5e-4 at 5 minutes in the room); the rods, from
///   their ceiling 1e2/rho, need 20-40 minutes to come down to the room's goal (2.7e-2
///   scotopic cd/m^2 at 5 minutes, 1.1e-3 at 40, goal 1e-3);
/// - a 2e-4 cd/m^2 board is above the settled cones' threshold, but at this level the rod
///   term of the rendering carries 10-20 times the cones' luminance, so while the rods are
///   not adapted Eq. 25's kappa (current over adapted rendering) is under 1/10: the board
///   shows at 0.5-1.2% of the display's white from 5 to 9 minutes (the legibility floor of
///   `tools/tests/cli_dark_room.rs` is 1%) and at about 23% at 40 minutes. The rods make the
///   chart legible;
/// - a brighter alcove does not show it: at 1.2e-3 cd/m^2 of white (an ordinary shadow in a
///   candle-lit room) the rod term is only about 3 times the cones' and the cones alone put
///   the letters above the floor by 5 minutes (measured: 43 of 58 letters legible at 5
///   minutes, 51 at 40; with the chart beside the flame, as before, 51 and 51);
/// - a darker one is lost in the camera: the simulated sensor's dark current (10 e-/s, not
///   removed by the calibration) is a veil on the rod channel near 1e-3 scotopic cd/m^2 (the
///   rods' goal here stays at 0.6-1e-3 whether the alcove is at 2e-5 or 1e-3 cd/m^2), which
///   already lowers the chart's contrast at 40 minutes; at a tenth of this level the letters
///   are gone in it.
pub const DARK_ROOM_ALCOVE_WHITE: f64 = 2.4e-4;
/// Seconds in the dim room before the balcony door opens.
pub const BALCONY_OPEN_S: f64 = 20.0;

/// The names `Scenario::parse` accepts.
pub const SCENARIO_NAMES: &str = "dark-room, balcony, sunset, moonlight, chart";

impl Scenario {
    /// Parses a scenario name; `chart` takes the luminance and illuminant given.
    pub fn parse(
        name: &str,
        chart_luminance: f64,
        chart_illuminant: Illuminant,
    ) -> Result<Scenario, String> {
        Ok(match name {
            "dark-room" => Scenario::DarkRoom,
            "balcony" => Scenario::Balcony,
            "sunset" => Scenario::Sunset,
            "moonlight" => Scenario::Moonlight,
            "chart" => {
                if !(chart_luminance.is_finite() && chart_luminance > 0.0) {
                    return Err(format!(
                        "luminance {chart_luminance}: expected a positive number of cd/m^2"
                    ));
                }
                Scenario::Chart {
                    luminance_cd_m2: chart_luminance,
                    illuminant: chart_illuminant,
                }
            }
            other => {
                return Err(format!(
                    "unknown scenario {other:?}; expected one of {SCENARIO_NAMES}"
                ))
            }
        })
    }

    /// The scenario's name.
    pub fn name(&self) -> &'static str {
        match self {
            Scenario::DarkRoom => "dark-room",
            Scenario::Balcony => "balcony",
            Scenario::Sunset => "sunset",
            Scenario::Moonlight => "moonlight",
            Scenario::Chart { .. } => "chart",
        }
    }

    /// The whole story, scene seconds: 60 s of sun plus 40 minutes; 20 s in the room plus 40 s
    /// outside; two hours of dusk; 30 s of walkers; 1 s of chart.
    pub fn default_duration_s(&self) -> f64 {
        match self {
            Scenario::DarkRoom => DARK_ROOM_STEP_S + 40.0 * 60.0,
            Scenario::Balcony => BALCONY_OPEN_S + 40.0,
            Scenario::Sunset => 2.0 * 3600.0,
            Scenario::Moonlight => 30.0,
            Scenario::Chart { .. } => 1.0,
        }
    }

    /// Scene seconds per clip second by default: the long stories are timelapses (a frame every
    /// 6 s of the dark room and every 12 s of the sunset at 10 fps), the others real time.
    pub fn default_time_scale(&self) -> f64 {
        match self {
            Scenario::DarkRoom => 60.0,
            Scenario::Sunset => 120.0,
            _ => 1.0,
        }
    }

    /// Lights, emitters and walkers of the scenario for a frame of aspect ratio `aspect`.
    pub fn build(&self, aspect: f64) -> ScenarioSpec {
        let a = aspect;
        // The sky band above the charts (balcony, sunset): everything above this line.
        let sky = |light, rel| Emitter {
            shape: Shape::Rect {
                x0: -1e3,
                y0: -1e3,
                x1: 1e3,
                y1: SKY_BOTTOM,
            },
            light,
            relative_luminance: rel,
        };
        match *self {
            Scenario::DarkRoom => {
                // The candle stands in front of the ColorChecker; the resolution chart hangs in
                // the alcove to the right, out of the flame's direct light (see
                // `DARK_ROOM_ALCOVE_WHITE` for why it is there and that dark).
                let flame = (0.25 * a, 0.83);
                ScenarioSpec {
                    lights: vec![
                        Light {
                            name: "sunlight",
                            illuminant: Illuminant::D65,
                            falloff: Falloff::Uniform,
                            // 1e4 cd/m^2 of sunlit white, off at the step into the room.
                            timeline: Timeline(vec![
                                (0.0, 1e4),
                                (DARK_ROOM_STEP_S, 1e4),
                                (DARK_ROOM_STEP_S, 0.0),
                            ]),
                        },
                        Light {
                            name: "candle",
                            illuminant: Illuminant::Planck(1900.0),
                            // Direct light inverse-square-like: half the irradiance at 0.1 H
                            // (about 15 cm in a 1.5 m high view), about 2% at the ColorChecker's
                            // far corner, so the lit part spans two decades. The alcove's jamb
                            // (x = 0.49 A, in the gap between the two panels, a 0.03 H
                            // penumbra) stops it short of the chart; the alcove gets only the
                            // light the room bounces into it.
                            falloff: Falloff::Alcove {
                                x: flame.0,
                                y: flame.1,
                                radius: 0.1,
                                edge_x: 0.49 * a,
                                penumbra: 0.03,
                                bounce: DARK_ROOM_ALCOVE_WHITE / DARK_ROOM_CANDLE_WHITE,
                            },
                            // The wax and the wall nearest the flame at about 1 cd/m^2.
                            timeline: Timeline::constant(DARK_ROOM_CANDLE_WHITE),
                        },
                    ],
                    emitters: vec![Emitter {
                        shape: Shape::Ellipse {
                            cx: flame.0,
                            cy: flame.1,
                            rx: 0.008,
                            ry: 0.022,
                        },
                        light: 1,
                        // A candle flame is about 5000 cd/m^2 (over 1.2 cd/m^2 of white).
                        relative_luminance: 4000.0,
                    }],
                    candle: Some(flame),
                    sky: false,
                    walkers: vec![],
                }
            }
            Scenario::Balcony => ScenarioSpec {
                lights: vec![
                    Light {
                        name: "room",
                        illuminant: Illuminant::A,
                        falloff: Falloff::Point {
                            x: 0.2 * a,
                            y: 0.1,
                            radius: 1.0,
                        },
                        // A dim room: 0.1 cd/m^2 on the brightest surfaces.
                        timeline: Timeline::constant(0.12),
                    },
                    Light {
                        name: "daylight",
                        illuminant: Illuminant::D65,
                        falloff: Falloff::Uniform,
                        // The door opens at 20 s: daylight ramps to 3000 cd/m^2 of white in
                        // 1.5 s.
                        timeline: Timeline(vec![
                            (0.0, 0.0),
                            (BALCONY_OPEN_S, 0.0),
                            (BALCONY_OPEN_S, 0.12),
                            (BALCONY_OPEN_S + 1.5, 3000.0),
                        ]),
                    },
                ],
                // The bright sky: three times the sunlit white (about 9000 cd/m^2).
                emitters: vec![sky(1, 3.0)],
                candle: None,
                sky: true,
                walkers: vec![],
            },
            Scenario::Sunset => ScenarioSpec {
                lights: vec![
                    Light {
                        name: "sun",
                        illuminant: Illuminant::Planck(3000.0),
                        falloff: Falloff::Uniform,
                        // Low warm sun fading through civil twilight.
                        timeline: Timeline(vec![
                            (0.0, 400.0),
                            (600.0, 150.0),
                            (1200.0, 20.0),
                            (1800.0, 1.0),
                            (2400.0, 0.05),
                            (3000.0, 0.002),
                            (3600.0, 0.0),
                        ]),
                    },
                    Light {
                        name: "skylight",
                        illuminant: Illuminant::Planck(9000.0),
                        falloff: Falloff::Uniform,
                        // Blue skylight: civil, nautical, astronomical twilight.
                        timeline: Timeline(vec![
                            (0.0, 60.0),
                            (1200.0, 10.0),
                            (1800.0, 1.5),
                            (2700.0, 0.1),
                            (3600.0, 0.005),
                            (4800.0, 0.0005),
                            (7200.0, 0.0003),
                        ]),
                    },
                    Light {
                        name: "moon",
                        illuminant: Illuminant::Planck(4100.0),
                        falloff: Falloff::Uniform,
                        // Moonlit white (full moon high: 0.02-0.05 cd/m^2).
                        timeline: Timeline::constant(0.02),
                    },
                    Light {
                        name: "lamp",
                        illuminant: Illuminant::Planck(2700.0),
                        falloff: Falloff::Point {
                            x: 0.12 * a,
                            y: 0.3,
                            radius: 0.6,
                        },
                        // A street lamp switches on at 45 minutes.
                        timeline: Timeline(vec![(0.0, 0.0), (2700.0, 0.0), (2700.0, 0.8)]),
                    },
                ],
                emitters: vec![
                    sky(1, 2.5),
                    Emitter {
                        shape: Shape::Ellipse {
                            cx: 0.8 * a,
                            cy: 0.08,
                            rx: 0.025,
                            ry: 0.025,
                        },
                        light: 2,
                        // The moon's disc is about 2500 cd/m^2.
                        relative_luminance: 1.25e5,
                    },
                    Emitter {
                        shape: Shape::Ellipse {
                            cx: 0.12 * a,
                            cy: 0.3,
                            rx: 0.03,
                            ry: 0.03,
                        },
                        light: 3,
                        // A frosted lamp globe, a few thousand cd/m^2.
                        relative_luminance: 3000.0,
                    },
                ],
                candle: None,
                sky: true,
                walkers: vec![],
            },
            Scenario::Moonlight => {
                let flame = (0.5 * a, 0.80);
                ScenarioSpec {
                    lights: vec![
                        Light {
                            name: "moonlight",
                            illuminant: Illuminant::Planck(4100.0),
                            falloff: Falloff::Uniform,
                            // Moonlit white.
                            timeline: Timeline::constant(0.05),
                        },
                        Light {
                            name: "candle",
                            illuminant: Illuminant::Planck(1900.0),
                            falloff: Falloff::Point {
                                x: flame.0,
                                y: flame.1,
                                radius: 0.3,
                            },
                            // As bright as the moonlight next to the flame (Figure 10).
                            timeline: Timeline::constant(0.05),
                        },
                    ],
                    emitters: vec![Emitter {
                        shape: Shape::Ellipse {
                            cx: flame.0,
                            cy: flame.1,
                            rx: 0.008,
                            ry: 0.022,
                        },
                        light: 1,
                        // A 5000 cd/m^2 flame over 0.05 cd/m^2 of white.
                        relative_luminance: 1e5,
                    }],
                    candle: Some(flame),
                    sky: false,
                    walkers: vec![
                        // Walking pace: about a body height per second; dark skin, blue shirt,
                        // black trousers.
                        Walker {
                            x0: -0.2,
                            speed: 0.35,
                            height: 0.55,
                            ground: 0.98,
                            cadence: 1.8,
                            patches: [0, 12, 23],
                        },
                        // Light skin, red top, grey trousers, walking left.
                        Walker {
                            x0: a + 0.3,
                            speed: -0.25,
                            height: 0.6,
                            ground: 1.02,
                            cadence: 1.6,
                            patches: [1, 14, 21],
                        },
                        // Slower, far back: smaller, orange-yellow coat.
                        Walker {
                            x0: 0.3 * a,
                            speed: 0.12,
                            height: 0.35,
                            ground: 0.9,
                            cadence: 1.4,
                            patches: [1, 11, 22],
                        },
                    ],
                }
            }
            Scenario::Chart {
                luminance_cd_m2,
                illuminant,
            } => ScenarioSpec {
                lights: vec![Light {
                    name: "chart light",
                    illuminant,
                    falloff: Falloff::Uniform,
                    timeline: Timeline::constant(luminance_cd_m2),
                }],
                emitters: vec![],
                candle: None,
                sky: false,
                walkers: vec![],
            },
        }
    }
}

/// Bottom of the sky band, units of H.
pub const SKY_BOTTOM: f64 = 0.17;

/// A scenario made concrete.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioSpec {
    /// The lights (at most [`super::MAX_LIGHTS`]).
    pub lights: Vec<Light>,
    /// Emitters in view.
    pub emitters: Vec<Emitter>,
    /// A candle (wax stick below the flame at this position).
    pub candle: Option<(f64, f64)>,
    /// Whether the top band is a window on the sky (a window frame instead of wall).
    pub sky: bool,
    /// People walking by.
    pub walkers: Vec<Walker>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timelines_interpolate_in_log_and_step() {
        let t = Timeline(vec![(0.0, 1.0), (10.0, 100.0), (10.0, 0.0), (20.0, 4.0)]);
        assert_eq!(t.at(-5.0), 1.0);
        // Halfway in log between 1 and 100 is 10.
        assert!((t.at(5.0) - 10.0).abs() < 1e-9);
        // The step: at 10 s the second keyframe holds.
        assert!((t.at(9.999_999) - 100.0).abs() < 1e-3);
        assert_eq!(t.at(10.0), 0.0);
        // From 0 to 4 is linear.
        assert!((t.at(15.0) - 2.0).abs() < 1e-12);
        assert_eq!(t.at(1e9), 4.0);
        assert_eq!(t.max(), 100.0);
    }

    #[test]
    fn scenarios_follow_the_papers_levels() {
        let dark = Scenario::DarkRoom.build(1.8);
        assert_eq!(dark.lights[0].timeline.at(30.0), 1e4);
        assert_eq!(dark.lights[0].timeline.at(61.0), 0.0);
        assert_eq!(dark.lights[1].illuminant, Illuminant::Planck(1900.0));
        assert_eq!(Scenario::DarkRoom.default_duration_s(), 2460.0);
        let b = Scenario::Balcony.build(1.8);
        assert!((b.lights[1].timeline.at(30.0) - 3000.0).abs() < 1e-9);
        assert_eq!(b.lights[1].timeline.at(10.0), 0.0);
        let s = Scenario::Sunset.build(1.8);
        // Two hours later only the moon (0.02) and the lamp light the scene.
        let at = |t| {
            s.lights
                .iter()
                .map(|l| l.timeline.at(t))
                .collect::<Vec<_>>()
        };
        assert!(at(7200.0)[0] == 0.0 && at(7200.0)[3] == 0.8);
        assert!(at(0.0)[0] > 100.0);
        assert!(Scenario::parse("kitchen", 1.0, Illuminant::D65)
            .unwrap_err()
            .contains("dark-room"));
        assert!(Scenario::parse("chart", -1.0, Illuminant::D65).is_err());
    }

    #[test]
    fn alcove_falloff_by_hand() {
        // Source at the origin, radius 0.1, jamb at x = 1 with a 0.2 penumbra, 1% bounce.
        let f = Falloff::Alcove {
            x: 0.0,
            y: 0.0,
            radius: 0.1,
            edge_x: 1.0,
            penumbra: 0.2,
            bounce: 0.01,
        };
        let near = |a: f64, b: f64| (a - b).abs() < 1e-12;
        // At the source: 0.99 * 1 + 0.01.
        assert!(near(f.at(0.0, 0.0), 1.0));
        // One radius away, in the light: 0.99 * 0.5 + 0.01.
        assert!(near(f.at(0.0, 0.1), 0.505));
        // The jamb's middle: direct 1 / (1 + 100), half of it gets past.
        assert!(near(f.at(1.0, 0.0), 0.99 * 0.5 / 101.0 + 0.01));
        // Beyond the penumbra only the bounce; on the source's side of the jamb no shadow.
        assert!(near(f.at(1.1, 0.0), 0.01) && near(f.at(3.0, 0.5), 0.01));
        assert!(near(f.at(-1.0, 0.0), 0.99 / 101.0 + 0.01));
        // A source on the other side throws the shadow the other way.
        let g = Falloff::Alcove {
            x: 2.0,
            y: 0.0,
            radius: 0.1,
            edge_x: 1.0,
            penumbra: 0.2,
            bounce: 0.01,
        };
        assert!(near(g.at(0.5, 0.0), 0.01) && g.at(1.5, 0.0) > 0.01);
    }

    #[test]
    fn dark_room_chart_is_in_the_alcove_and_the_colorchecker_in_the_candle_light() {
        use super::super::scene::Layout;
        let aspect = 1320.0 / 736.0;
        let spec = Scenario::DarkRoom.build(aspect);
        let layout = Layout::new(aspect, &spec);
        let candle = &spec.lights[1];
        let bounce = DARK_ROOM_ALCOVE_WHITE / DARK_ROOM_CANDLE_WHITE;
        // Every point of the chart's board gets the alcove's light only.
        let (x0, y0, x1, y1) = layout.board();
        for i in 0..=10 {
            for j in 0..=10 {
                let (x, y) = (
                    x0 + (x1 - x0) * i as f64 / 10.0,
                    y0 + (y1 - y0) * j as f64 / 10.0,
                );
                let w = DARK_ROOM_CANDLE_WHITE * candle.falloff.at(x, y);
                assert!(
                    (w - DARK_ROOM_ALCOVE_WHITE).abs() < 1e-12,
                    "{w} at ({x}, {y})"
                );
            }
        }
        // The ColorChecker is candle-lit: every cell centre at least 2% of the flame's white,
        // far above the alcove.
        let (cx, cy, cell) = layout.colorchecker();
        for j in 0..4 {
            for i in 0..6 {
                let f = candle.falloff.at(
                    cx + (i as f64 + 0.575) * cell,
                    cy + (j as f64 + 0.575) * cell,
                );
                assert!(f > 0.015 && f > 50.0 * bounce, "cell ({i}, {j}): {f}");
            }
        }
    }

    #[test]
    fn illuminants_parse_names_and_temperatures() {
        assert_eq!(Illuminant::parse("D65").unwrap(), Illuminant::D65);
        assert_eq!(Illuminant::parse("a").unwrap(), Illuminant::A);
        assert_eq!(
            Illuminant::parse("planck:4100").unwrap(),
            Illuminant::Planck(4100.0)
        );
        assert_eq!(
            Illuminant::parse("1900K").unwrap(),
            Illuminant::Planck(1900.0)
        );
        assert!(Illuminant::parse("100").is_err());
        assert!(Illuminant::parse("warm").is_err());
    }

    #[test]
    fn shapes_span_rows_by_hand() {
        let e = Shape::Ellipse {
            cx: 1.0,
            cy: 1.0,
            rx: 2.0,
            ry: 1.0,
        };
        let (a, b) = e.span(1.0).unwrap();
        assert!((a + 1.0).abs() < 1e-12 && (b - 3.0).abs() < 1e-12);
        assert!(e.span(2.0).is_none());
        let bar = Shape::Bar {
            x_top: 0.0,
            y_top: 0.0,
            x_bottom: 1.0,
            y_bottom: 1.0,
            half_width: 0.1,
        };
        let (a, b) = bar.span(0.5).unwrap();
        assert!((a - 0.4).abs() < 1e-12 && (b - 0.6).abs() < 1e-12);
        assert!(bar.contains(0.5, 0.5) && !bar.contains(0.2, 0.5));
    }
}
