//! One target per input: the job TOML, OBJ and MTL readers ([`text`]), the checkpoint reader
//! ([`checkpoint`]), the canonical block encoding of result values ([`values`]) and the
//! coordinator's handling of every worker message ([`messages`]).

pub mod checkpoint;
pub mod messages;
pub mod text;
pub mod values;

use crate::driver::Target;

/// Every target's name, in the order `all` runs them.
pub const NAMES: [&str; 6] = ["job", "obj", "mtl", "checkpoint", "values", "messages"];

/// The target called `name` (its fixtures built).
pub fn by_name(name: &str) -> Option<Box<dyn Target>> {
    Some(match name {
        "job" => Box::new(text::Text::new(text::Part::Job)),
        "obj" => Box::new(text::Text::new(text::Part::Obj)),
        "mtl" => Box::new(text::Text::new(text::Part::Mtl)),
        "checkpoint" => Box::new(checkpoint::CheckpointTarget::new()),
        "values" => Box::new(values::Values::new()),
        "messages" => Box::new(messages::Messages::new()),
        _ => return None,
    })
}
