//! A job's focus [`Method`] as a scan's per-site procedure ([`MethodFocus`]), with its settings
//! and what the smart stack carries from site to site.

use bloodscan_protocol::{Method, StackDiagnostics};

use super::Hardware;
use super::autofocus::FastAutofocus;
use super::scan::{SiteFocus, TakenStill};
use super::smart_stack::{SiteMemory, SmartStackSettings, smart_stack};
use super::stack::{StackSettings, plain_stack};
use crate::hardware::Resolution;

/// A method as a scan's per-site procedure, with its settings and site-to-site memory.
#[derive(Debug)]
pub struct MethodFocus {
    method: Method,
    stack: StackSettings,
    af: FastAutofocus,
    settings: SmartStackSettings,
    memory: SiteMemory,
}

impl MethodFocus {
    /// The method with its default settings, keeping stills at `resolution`.
    pub fn new(method: Method, resolution: Resolution) -> Self {
        let mut settings = match method {
            Method::Smart => SmartStackSettings::improved(),
            Method::SmartPaper | Method::Plain => SmartStackSettings::paper(),
        };
        settings.stack.resolution = resolution;
        let stack = StackSettings {
            resolution,
            ..StackSettings::default()
        };
        Self {
            method,
            stack,
            af: FastAutofocus::default(),
            settings,
            memory: SiteMemory::default(),
        }
    }

    /// The method with a job's stack size and spacing.
    pub fn configured(
        method: Method,
        resolution: Resolution,
        images: usize,
        dz_steps: i64,
    ) -> Self {
        let mut focus = MethodFocus::new(method, resolution);
        focus.stack.images = images;
        focus.stack.dz_steps = dz_steps;
        focus.settings.stack.images = images;
        focus.settings.stack.dz_steps = dz_steps;
        focus
    }

    /// The stage as configured: its z step and the objective's clearance above focus, µm.
    pub fn with_z_stage(mut self, z_step_um: f64, clearance_um: f64) -> Self {
        self.settings.z_step_um = z_step_um;
        self.settings.clearance_um = clearance_um;
        self
    }

    /// Images in each final stack.
    pub fn images(&self) -> usize {
        self.stack.images
    }

    /// What the smart stack has learned so far.
    pub fn memory(&self) -> &SiteMemory {
        &self.memory
    }

    /// Restores what an earlier life of the scan learned.
    pub fn set_memory(&mut self, memory: SiteMemory) {
        self.memory = memory;
    }
}

impl SiteFocus for MethodFocus {
    fn method(&self) -> &str {
        self.method.name()
    }

    fn focus(
        &mut self,
        hw: &mut Hardware<'_>,
        centre_z_steps: i64,
    ) -> (StackDiagnostics, Vec<TakenStill>) {
        match self.method {
            Method::Plain => plain_stack(hw, &self.stack, &self.af),
            Method::SmartPaper | Method::Smart => smart_stack(
                hw,
                self.method.name(),
                &self.settings,
                centre_z_steps,
                &mut self.memory,
            ),
        }
    }
}
