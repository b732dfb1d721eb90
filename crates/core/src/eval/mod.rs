//! Closed-loop evaluation of policies in their environments.
pub mod obstacle;
pub mod pusht;
