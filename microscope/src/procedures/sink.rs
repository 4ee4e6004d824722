//! Where a scan's finished sites go: a push interface in the manner of ripgrep's `Sink`. A scan
//! hands each site to one [`SiteSink`]; small sinks compose in order with [`SiteSink::then`], so
//! each step (save policy, spool, resume state, live stream) does one thing and is tested alone.

/// What a sink tells the scan after a site.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Flow {
    /// Go on to the next site.
    Continue,
    /// Stop the scan cleanly after this site, for this reason.
    Stop(String),
}

/// Receives each finished site of a scan, in order.
pub trait SiteSink<Site: ?Sized> {
    /// Why a site could not be taken (the scan ends with it).
    type Error;

    /// Takes one finished site; [`Flow::Stop`] ends the scan after it.
    fn site(&mut self, site: &Site) -> Result<Flow, Self::Error>;

    /// This sink, then `next` for every site this one lets continue.
    fn then<N>(self, next: N) -> Then<Self, N>
    where
        Self: Sized,
        N: SiteSink<Site, Error = Self::Error>,
    {
        Then { first: self, next }
    }
}

impl<Site: ?Sized, S: SiteSink<Site> + ?Sized> SiteSink<Site> for &mut S {
    type Error = S::Error;
    fn site(&mut self, site: &Site) -> Result<Flow, S::Error> {
        (**self).site(site)
    }
}

impl<Site: ?Sized, S: SiteSink<Site> + ?Sized> SiteSink<Site> for Box<S> {
    type Error = S::Error;
    fn site(&mut self, site: &Site) -> Result<Flow, S::Error> {
        (**self).site(site)
    }
}

/// An optional step: `None` lets every site through.
impl<Site: ?Sized, S: SiteSink<Site>> SiteSink<Site> for Option<S> {
    type Error = S::Error;
    fn site(&mut self, site: &Site) -> Result<Flow, S::Error> {
        match self {
            Some(sink) => sink.site(site),
            None => Ok(Flow::Continue),
        }
    }
}

/// Two sinks in order: the second sees a site only if the first continues.
#[derive(Debug)]
pub struct Then<A, B> {
    first: A,
    next: B,
}

impl<A, B> Then<A, B> {
    /// The two sinks back.
    pub fn into_parts(self) -> (A, B) {
        (self.first, self.next)
    }
}

impl<Site: ?Sized, A, B> SiteSink<Site> for Then<A, B>
where
    A: SiteSink<Site>,
    B: SiteSink<Site, Error = A::Error>,
{
    type Error = A::Error;
    fn site(&mut self, site: &Site) -> Result<Flow, A::Error> {
        match self.first.site(site)? {
            Flow::Continue => self.next.site(site),
            stop @ Flow::Stop(_) => Ok(stop),
        }
    }
}

/// A sink from a closure.
#[derive(Debug)]
pub struct FnSink<F>(F);

/// A sink that calls `f` with each site.
pub fn from_fn<Site: ?Sized, E, F>(f: F) -> FnSink<F>
where
    F: FnMut(&Site) -> Result<Flow, E>,
{
    FnSink(f)
}

impl<Site: ?Sized, E, F> SiteSink<Site> for FnSink<F>
where
    F: FnMut(&Site) -> Result<Flow, E>,
{
    type Error = E;
    fn site(&mut self, site: &Site) -> Result<Flow, E> {
        (self.0)(site)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn then_runs_in_order_and_stops_at_the_first_stop() {
        let mut seen = Vec::new();
        {
            let first = from_fn(|n: &u32| {
                seen.push(("first", *n));
                Ok::<_, ()>(if *n == 2 {
                    Flow::Stop("two".into())
                } else {
                    Flow::Continue
                })
            });
            let mut later = Vec::new();
            let mut chain = first.then(from_fn(|n: &u32| {
                later.push(*n);
                Ok(Flow::Continue)
            }));
            assert_eq!(chain.site(&1), Ok(Flow::Continue));
            assert_eq!(chain.site(&2), Ok(Flow::Stop("two".into())));
            assert_eq!(later, vec![1]);
        }
        assert_eq!(seen, vec![("first", 1), ("first", 2)]);
    }

    #[test]
    fn an_absent_step_lets_every_site_through() {
        type Step = FnSink<fn(&u32) -> Result<Flow, ()>>;
        let mut none: Option<Step> = None;
        assert_eq!(none.site(&1), Ok(Flow::Continue));
        let mut some = Some(from_fn(|_: &u32| Ok::<_, ()>(Flow::Stop("x".into()))));
        assert_eq!(some.site(&1), Ok(Flow::Stop("x".into())));
    }

    #[test]
    fn an_error_ends_the_chain() {
        let mut reached = false;
        let mut chain = from_fn(|_: &u32| Err::<Flow, _>("full")).then(from_fn(|_: &u32| {
            reached = true;
            Ok(Flow::Continue)
        }));
        assert_eq!(chain.site(&1), Err("full"));
        assert!(!reached);
    }
}
