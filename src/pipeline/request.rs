//! What a protocol adapter asks the pipeline for.

use std::time::{Duration, Instant};

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::formats::{self, Format};
use crate::geometry::Point;
use crate::geometry::refine::MAX_PASSES;
use crate::geometry::rotation::MAX_ROTATIONS;
use crate::pipeline::DEFAULT_MODEL;

/// Which outputs to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Outputs {
    pub normals: bool,
    pub sharp: bool,
}

impl Default for Outputs {
    fn default() -> Self {
        Self { normals: true, sharp: true }
    }
}

impl Outputs {
    pub fn parse<'a>(names: impl IntoIterator<Item = &'a str>) -> Result<Self> {
        let mut out = Outputs { normals: false, sharp: false };
        for name in names {
            match name.trim() {
                "normals" => out.normals = true,
                "sharp" => out.sharp = true,
                "" => {}
                other => return Err(Error::UnknownOutput(other.to_string())),
            }
        }
        if !out.normals && !out.sharp {
            return Err(Error::InvalidParameter {
                name: "outputs",
                message: "ask for at least one of `normals`, `sharp`".into(),
            });
        }
        Ok(out)
    }
}

/// How to choose the sign of the (unoriented) normals.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Orient {
    #[default]
    None,
    /// Propagation over the kNN graph, outward per connected component.
    Consistent,
    /// Towards a sensor position.
    Viewpoint([f32; 3]),
    /// Each point towards the sensor of the scan it came from, as its file says (E57 scan poses, a PCD
    /// `VIEWPOINT`).
    Sensor,
}

impl Orient {
    /// Query-string form: `none`, `consistent`, `sensor` or `viewpoint:x,y,z`.
    pub fn parse(s: &str) -> Result<Self> {
        let bad = |m: String| Error::InvalidParameter { name: "orient", message: m };
        match s.trim() {
            "" | "none" => Ok(Orient::None),
            "consistent" => Ok(Orient::Consistent),
            "sensor" => Ok(Orient::Sensor),
            v if v.starts_with("viewpoint:") => {
                let coords: Vec<f32> = v["viewpoint:".len()..]
                    .split(',')
                    .map(|c| c.trim().parse::<f32>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| bad(format!("`{v}`: expected viewpoint:x,y,z with three numbers")))?;
                Self::viewpoint(&coords)
            }
            other => Err(bad(format!("`{other}`: expected none, consistent, sensor or viewpoint:x,y,z"))),
        }
    }

    pub fn viewpoint(coords: &[f32]) -> Result<Self> {
        match coords {
            [x, y, z] if [x, y, z].iter().all(|c| c.is_finite()) => Ok(Orient::Viewpoint([*x, *y, *z])),
            _ => Err(Error::InvalidParameter {
                name: "orient",
                message: "a viewpoint needs three finite coordinates".into(),
            }),
        }
    }
}

/// JSON form: `"none"`, `"consistent"`, `"sensor"` or `{"viewpoint": [x, y, z]}`.
impl<'de> Deserialize<'de> for Orient {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Repr {
            Name(String),
            Viewpoint { viewpoint: Vec<f32> },
        }
        match Repr::deserialize(d).map_err(|_| {
            serde::de::Error::custom(
                "`orient` must be \"none\", \"consistent\", \"sensor\" or {\"viewpoint\": [x, y, z]}",
            )
        })? {
            Repr::Name(name) if name == "viewpoint" || name.starts_with("viewpoint:") => {
                Orient::parse(&name).map_err(serde::de::Error::custom)
            }
            Repr::Name(name) => match name.as_str() {
                "none" => Ok(Orient::None),
                "consistent" => Ok(Orient::Consistent),
                "sensor" => Ok(Orient::Sensor),
                other => Err(serde::de::Error::custom(format!(
                    "unknown orient `{other}`: expected none, consistent, sensor or {{\"viewpoint\": [x, y, z]}}"
                ))),
            },
            Repr::Viewpoint { viewpoint } => Orient::viewpoint(&viewpoint).map_err(serde::de::Error::custom),
        }
    }
}

/// How many passes a learned model makes over the cloud, each turned by another rotation and tiled anew, their
/// answers averaged (`geometry::rotation`): more accurate, and as many times the inference. `pca` is
/// rotation-invariant and answers the same for any count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rotations(usize);

impl Rotations {
    /// One pass: the plain prediction.
    pub const ONE: Rotations = Rotations(1);
    pub(crate) const RANGE: Count = Count { name: "rotations", min: 1, max: MAX_ROTATIONS };

    /// A client's count, checked: 1 to `MAX_ROTATIONS`.
    pub fn new(n: u64) -> Result<Self> {
        Self::RANGE.check(n).map(Rotations)
    }

    /// The query-string / parameter form.
    pub fn parse(s: &str) -> Result<Self> {
        Self::RANGE.parse(s).map(Rotations)
    }

    pub fn get(self) -> usize {
        self.0
    }
}

/// Passes of the feature-preserving filter over a learned model's merged normals (`geometry::refine`); 0 serves the
/// networks' normals as they are. `pca` is served as it is whatever the count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RefinePasses(usize);

impl RefinePasses {
    /// What a server serves unless configured otherwise.
    pub const DEFAULT: RefinePasses = RefinePasses(2);
    pub const NONE: RefinePasses = RefinePasses(0);
    pub(crate) const RANGE: Count = Count { name: "refine", min: 0, max: MAX_PASSES };

    /// A client's count, checked: 0 to `MAX_PASSES`.
    pub fn new(n: u64) -> Result<Self> {
        Self::RANGE.check(n).map(RefinePasses)
    }

    /// The query-string / parameter form.
    pub fn parse(s: &str) -> Result<Self> {
        Self::RANGE.parse(s).map(RefinePasses)
    }

    pub fn get(self) -> usize {
        self.0
    }
}

/// The whole numbers a named request parameter accepts: a client's count is checked against them before it sizes
/// any work.
pub(crate) struct Count {
    pub(crate) name: &'static str,
    pub(crate) min: usize,
    pub(crate) max: usize,
}

impl Count {
    fn check(&self, n: u64) -> Result<usize> {
        match usize::try_from(n) {
            Ok(n) if (self.min..=self.max).contains(&n) => Ok(n),
            _ => Err(self.invalid(&n.to_string())),
        }
    }

    fn parse(&self, s: &str) -> Result<usize> {
        let s = s.trim();
        let n = s.parse::<u64>().map_err(|_| self.invalid(&format!("`{}`", crate::error::clip(s))))?;
        self.check(n)
    }

    fn invalid(&self, what: &str) -> Error {
        Error::InvalidParameter {
            name: self.name,
            message: format!("{what}: expected a whole number from {} to {}", self.min, self.max),
        }
    }
}

pub enum Input {
    /// Bytes still to decode.
    Encoded { format: Format, bytes: Vec<u8> },
    /// Points an adapter already parsed (e.g. together with a JSON body), and how long that took.
    Points { points: Vec<Point>, decode: Duration },
    /// Points of which only the first `answered` are asked about; the others are their context (a scanner
    /// frame's neighbourhood), read by the model but answered only as far as it gets to them for free.
    Around { points: Vec<Point>, answered: usize, decode: Duration },
}

impl Input {
    /// The points, decoded and checked against the cloud limit, and how long decoding took.
    pub fn decode(self, max_points: usize) -> Result<(Vec<Point>, Duration)> {
        match self {
            Input::Encoded { format, bytes } => {
                let t = Instant::now();
                let points = formats::decode_points(format, bytes, max_points)?;
                Ok((points, t.elapsed()))
            }
            Input::Points { points, decode } | Input::Around { points, decode, .. } => {
                formats::validate(&points, max_points)?;
                Ok((points, decode))
            }
        }
    }
}

/// What a request asks of the pipeline besides its cloud: every protocol maps its wire format onto this, and only
/// this.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestOptions {
    /// The model's name; [`RequestOptions::model_or_default`] resolves a request that names none.
    pub model: String,
    pub outputs: Outputs,
    pub orient: Orient,
    /// `None`: the server's default (`--rotations`).
    pub rotations: Option<Rotations>,
    /// `None`: the server's default (`--refine-passes`).
    pub refine: Option<RefinePasses>,
}

impl Default for RequestOptions {
    fn default() -> Self {
        Self {
            model: DEFAULT_MODEL.to_string(),
            outputs: Outputs::default(),
            orient: Orient::None,
            rotations: None,
            refine: None,
        }
    }
}

impl RequestOptions {
    /// The model a request names, or [`DEFAULT_MODEL`] where it names none. (An empty name is a name, and no
    /// model's: only a wire format that cannot tell absent from empty, as protobuf's strings, maps it to `None`.)
    pub fn model_or_default(name: Option<&str>) -> String {
        name.unwrap_or(DEFAULT_MODEL).to_string()
    }
}

pub struct PredictRequest {
    pub input: Input,
    pub options: RequestOptions,
}
