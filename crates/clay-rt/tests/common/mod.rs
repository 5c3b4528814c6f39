//! What the runtime's integration tests share.

use clay_core::surface::{Schedule, SurfaceCommand};
use clay_core::Command;
use clay_rt::CommandSender;

/// Queue a grouped refresh of the surface to `heights` (m, one per pin in row-major order).
pub fn queue_display(sender: &CommandSender, heights: impl IntoIterator<Item = f64>) {
    for (pin, height) in heights.into_iter().enumerate() {
        sender
            .send(Command::Surface(SurfaceCommand::DisplayTarget { pin, height }))
            .unwrap();
    }
    sender
        .send(Command::Surface(SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        }))
        .unwrap();
}
