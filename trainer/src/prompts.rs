//! The paper's eight prompt templates (appendix, "Prompt templates used in
//! our experiments") and the per-task phrases that fill them.
//!
//! Placeholders: `[task]` (an imperative, "open the drawer"), `[task-obj]`
//! (the object the task is about, "drawer") and `[doing task]` (the
//! progressive form, "opening the drawer"). The phrases follow MetaWorld's
//! task descriptions; the paper does not list its own.

use promptlam_env::Task;

/// One template of the appendix table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Template {
    /// Short name for `--prompt NAME` and for embedding keys.
    pub name: &'static str,
    pub text: &'static str,
}

/// The appendix table, in its order: `--prompt N` is 1-based.
pub const TEMPLATES: [Template; 8] = [
    Template {
        name: "next-action",
        text: "The robot task is to [task]. Briefly, what is the next logical action for the robotic arm?",
    },
    Template {
        name: "best",
        text: "Do not describe background features. Focus on the robot arm and the [task-obj].",
    },
    Template {
        name: "see-gripper",
        text: "Do you see a robot gripper?",
    },
    Template {
        name: "is-there",
        text: "Is there [task-obj] and a robot in the image?",
    },
    Template {
        name: "caption",
        text: "Robot [doing task] on a table.",
    },
    Template {
        name: "point-gripper",
        text: "Point to the robotic arm gripper.",
    },
    Template {
        name: "point-grasp",
        text: "Point to where I should grasp to accomplish the following task - [task].",
    },
    Template {
        name: "segment",
        text: "Segment a robot.",
    },
];

/// What fills the placeholders for one task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TaskPhrases {
    pub task: &'static str,
    pub task_obj: &'static str,
    pub doing_task: &'static str,
}

/// The phrases for `task`.
pub fn phrases(task: Task) -> TaskPhrases {
    let (task_text, task_obj, doing_task) = match task {
        Task::Reach => (
            "reach the goal position",
            "goal position",
            "reaching the goal position",
        ),
        Task::Push => (
            "push the puck to the goal",
            "puck",
            "pushing the puck to the goal",
        ),
        Task::PickPlace => (
            "pick up the puck and place it at the goal",
            "puck",
            "picking up the puck and placing it at the goal",
        ),
        Task::DoorOpen => ("open the door", "door", "opening the door"),
        Task::DrawerOpen => ("open the drawer", "drawer", "opening the drawer"),
        Task::DrawerClose => ("close the drawer", "drawer", "closing the drawer"),
        Task::ButtonPressTopdown => (
            "press the button from the top",
            "button",
            "pressing the button from the top",
        ),
        Task::PegInsertSide => (
            "insert the peg into the hole from the side",
            "peg",
            "inserting the peg into the hole from the side",
        ),
        Task::WindowOpen => ("push and open the window", "window", "opening the window"),
        Task::WindowClose => ("push and close the window", "window", "closing the window"),
    };
    TaskPhrases {
        task: task_text,
        task_obj,
        doing_task,
    }
}

/// A `--prompt` that names no template and is not a template text either.
#[derive(Debug, thiserror::Error)]
pub enum PromptError {
    #[error("--prompt {0}: no template number {0}; the table has 1 to {n}", n = TEMPLATES.len())]
    NoSuchNumber(usize),
    #[error("--prompt `{0}`: unknown placeholder `[{1}]`; use [task], [task-obj] or [doing task]")]
    UnknownPlaceholder(String, String),
}

/// A prompt as given: a template of the table, or the user's own text.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PromptSpec {
    /// The table's name for it (`custom` for the user's text).
    pub name: String,
    pub template: String,
}

impl std::str::FromStr for PromptSpec {
    type Err = PromptError;

    /// A number 1..=8 or a template name picks from the table; anything else
    /// is a template text (its placeholders are checked here, so a typo fails
    /// before any work starts).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let from_table = |t: &Template| PromptSpec {
            name: t.name.to_string(),
            template: t.text.to_string(),
        };
        if let Ok(n) = s.trim().parse::<usize>() {
            return n
                .checked_sub(1)
                .and_then(|i| TEMPLATES.get(i))
                .map(from_table)
                .ok_or(PromptError::NoSuchNumber(n));
        }
        if let Some(t) = TEMPLATES.iter().find(|t| t.name == s.trim()) {
            return Ok(from_table(t));
        }
        let mut rest = s;
        while let Some(open) = rest.find('[') {
            let after = &rest[open + 1..];
            let Some(close) = after.find(']') else { break };
            let name = &after[..close];
            if !["task", "task-obj", "doing task"].contains(&name) {
                return Err(PromptError::UnknownPlaceholder(
                    s.to_string(),
                    name.to_string(),
                ));
            }
            rest = &after[close + 1..];
        }
        Ok(PromptSpec {
            name: "custom".into(),
            template: s.to_string(),
        })
    }
}

impl PromptSpec {
    /// The task instruction itself, MetaWorld's description ("open the
    /// drawer"), named `instruction`: what UniVLA embeds with its text
    /// encoder and what OTTER weighs the patches by.
    pub fn instruction() -> Self {
        PromptSpec {
            name: "instruction".into(),
            template: "[task]".into(),
        }
    }

    /// The template with `task`'s phrases in place.
    pub fn fill(&self, task: Task) -> String {
        fill(&self.template, task)
    }
}

/// `template` with `task`'s phrases in place of the placeholders.
pub fn fill(template: &str, task: Task) -> String {
    let p = phrases(task);
    template
        .replace("[task-obj]", p.task_obj)
        .replace("[doing task]", p.doing_task)
        .replace("[task]", p.task)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fills_every_placeholder_for_every_task() {
        for task in Task::ALL {
            for t in TEMPLATES {
                let filled = fill(t.text, task);
                assert!(!filled.contains('['), "{task:?} {}: {filled}", t.name);
            }
        }
        assert_eq!(
            fill(TEMPLATES[1].text, Task::DrawerOpen),
            "Do not describe background features. Focus on the robot arm and the drawer."
        );
        assert_eq!(
            fill(TEMPLATES[4].text, Task::PegInsertSide),
            "Robot inserting the peg into the hole from the side on a table."
        );
        assert_eq!(
            fill(TEMPLATES[0].text, Task::Push),
            "The robot task is to push the puck to the goal. Briefly, what is the next logical action for the robotic arm?"
        );
    }

    #[test]
    fn picks_templates_by_number_name_or_text() {
        let best: PromptSpec = "best".parse().unwrap();
        assert_eq!(best, "2".parse().unwrap());
        assert_eq!(best.template, TEMPLATES[1].text);
        let segment: PromptSpec = "8".parse().unwrap();
        assert_eq!(segment.name, "segment");
        assert!(matches!(
            "9".parse::<PromptSpec>(),
            Err(PromptError::NoSuchNumber(9))
        ));
        assert!(matches!(
            "0".parse::<PromptSpec>(),
            Err(PromptError::NoSuchNumber(0))
        ));
        let custom: PromptSpec = "Where is the [task-obj] while [doing task]?"
            .parse()
            .unwrap();
        assert_eq!(custom.name, "custom");
        assert_eq!(
            custom.fill(Task::WindowClose),
            "Where is the window while closing the window?"
        );
        let err = "Look at [object].".parse::<PromptSpec>().unwrap_err();
        assert!(err.to_string().contains("[object]"), "{err}");
    }

    #[test]
    fn names_are_unique_and_the_best_is_the_papers() {
        let mut names: Vec<_> = TEMPLATES.iter().map(|t| t.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), TEMPLATES.len());
        assert!(
            TEMPLATES[1]
                .text
                .starts_with("Do not describe background features")
        );
    }
}
