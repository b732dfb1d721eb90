//! Rendering (owned by the render work; see PUSHT.md §1 Rendering).
